"""``AdjointView``: the adjoint ``Aᵀ`` of a :class:`~lfdeconv.projector.module.LightFieldProjector` as a view on its tensors."""
from __future__ import annotations

import warnings
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from lfdeconv.projector.module import LightFieldProjector

__all__ = ["AdjointView"]


def _deprecated(old: str, new: str) -> None:
    """Warn that ``AdjointView.old`` is a deprecated alias of ``new`` (at the caller of the alias)."""
    warnings.warn(f"AdjointView.{old} is deprecated; use {new}", DeprecationWarning, stacklevel=3)


class AdjointView:
    """The adjoint ``Aᵀ`` of a :class:`LightFieldProjector`, as a view that shares its tensors.

    ``view(image)`` and ``view.forward_project(image)`` are ``P.back_project(image)`` (image
    ``([B,] Y, X)`` → volume); ``view.back_project(volume)`` is ``P.forward_project(volume)``;
    ``view.T`` and ``view.adjoint()`` give ``P`` back. The background is not part of a linear
    operator and has no adjoint. ``A`` / ``A_adjoint`` are deprecated names.
    """

    def __init__(self, projector: LightFieldProjector) -> None:
        self.projector = projector

    def forward_project(self, image: torch.Tensor) -> torch.Tensor:
        """``P.back_project(image)``: image ``([B,] Y, X)`` → volume ``([B,] n_z, V_y, V_x)``."""
        return self.projector.back_project(image)

    def back_project(self, volume: torch.Tensor) -> torch.Tensor:
        """``P.forward_project(volume)``: volume ``([B,] n_z, V_y, V_x)`` → image ``([B,] Y, X)``."""
        return self.projector.forward_project(volume)

    def A(self, image: torch.Tensor) -> torch.Tensor:
        """Deprecated name of :meth:`forward_project`."""
        _deprecated("A()", "forward_project()")
        return self.forward_project(image)

    def A_adjoint(self, volume: torch.Tensor) -> torch.Tensor:
        """Deprecated name of :meth:`back_project`."""
        _deprecated("A_adjoint()", "back_project()")
        return self.back_project(volume)

    __call__ = forward_project

    def adjoint(self) -> LightFieldProjector:
        return self.projector

    @property
    def T(self) -> LightFieldProjector:
        return self.projector

    def __repr__(self) -> str:
        return f"AdjointView({self.projector!r})"
