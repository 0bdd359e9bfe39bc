"""A :class:`lfdeconv.LightFieldProjector` as a deepinv ``LinearPhysics``.

deepinv (https://deepinv.github.io) lays signals out as ``(B, C, ...)``. Here the volume is
``(B, n_z, Y, X)``, the depths as channels, so deepinv's 2-D priors and denoisers act on each
depth plane, and the measurement is ``(B, 1, Y, X)``. ``A`` is the projector's linear operator
``gain · (H g)`` and ``A_adjoint`` its exact adjoint ``Hᵀ (gain · f)``; both are one autograd
pair (see :class:`lfdeconv.LightFieldProjector`).

The background ``b`` is not linear, so it is not part of ``A``. As for deepinv's ``PET``
physics, ``A(x, add_background=True)`` adds it and :attr:`background` holds it, which is what
deepinv's MLEM/OSEM iterations use; :meth:`forward` (``physics(x)``) returns
``sensor(noise(A x + b))``, the model of the data.

Example::

    import deepinv as dinv
    from lfdeconv.interop.deepinv import LightFieldPhysics

    physics = LightFieldPhysics(projector)               # projector: a LightFieldProjector
    y = image[None, None]                                # (1, 1, Y, X)
    x = dinv.optim.MLEM(max_iter=50)(y, physics)          # Richardson–Lucy, (1, n_z, Y, X)
"""
from __future__ import annotations

from typing import Any

import torch

try:
    import deepinv as _deepinv
except ImportError as exc:  # pragma: no cover - exercised only without the optional dependency
    raise ImportError(
        "lfdeconv.interop.deepinv needs the optional dependency deepinv: pip install 'lfdeconv[deepinv]'"
        f" ({type(exc).__name__}: {exc})") from exc
except Exception as exc:  # noqa: BLE001 - deepinv is installed but fails on import (a broken torchvision, say)
    raise ImportError(
        f"lfdeconv.interop.deepinv: deepinv is installed but cannot be imported ({type(exc).__name__}: "
        f"{' '.join(str(exc).split())}); reinstall deepinv and a torchvision built for this torch "
        f"(torch {torch.__version__}), e.g. pip install --force-reinstall 'lfdeconv[deepinv]'") from exc

from lfdeconv.projector.module import LightFieldProjector


class LightFieldPhysics(_deepinv.physics.LinearPhysics):
    """deepinv ``LinearPhysics`` of a light field: volume ``(B, n_z, Y, X)`` ↔ image ``(B, 1, Y, X)``.

    Parameters
    ----------
    projector : LightFieldProjector
        Used, not copied: it is registered as the submodule ``projector``, so ``.to()`` of the
        physics moves it. Inputs take its dtype and device.
    noise_model : deepinv noise model, optional
        Default: none (deepinv's ``ZeroNoise``). For photon counts, ``deepinv.physics.PoissonNoise``.
    **kwargs
        Passed to ``LinearPhysics`` (``sensor_model``, ``max_iter``, ``tol``, ...).
    """

    def __init__(self, projector: LightFieldProjector, noise_model: Any = None, **kwargs: Any) -> None:
        if not isinstance(projector, LightFieldProjector):
            raise TypeError(f"projector must be a lfdeconv.LightFieldProjector, got {type(projector).__name__}")
        if noise_model is not None:
            kwargs["noise_model"] = noise_model
        kwargs.setdefault("device", projector.device)
        super().__init__(**kwargs)
        self.projector = projector

    @property
    def background(self) -> torch.Tensor | None:
        """The projector's background ``b`` (scalar or ``(Y, X)``), or None."""
        return self.projector.background

    @staticmethod
    def _volume(x: torch.Tensor, n_z: int) -> torch.Tensor:
        if not isinstance(x, torch.Tensor) or x.ndim != 4 or x.shape[1] != n_z:
            shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
            raise ValueError(f"x must be a volume (B, n_z={n_z}, Y, X) (the depths as channels); got {shape}")
        return x

    @staticmethod
    def _image(y: torch.Tensor) -> torch.Tensor:
        if not isinstance(y, torch.Tensor) or y.ndim != 4 or y.shape[1] != 1:
            shape = tuple(y.shape) if isinstance(y, torch.Tensor) else type(y).__name__
            raise ValueError(f"y must be an image (B, 1, Y, X); got {shape}")
        return y[:, 0]

    def A(self, x: torch.Tensor, add_background: bool = False, **kwargs: Any) -> torch.Tensor:
        """``gain · (H x)`` (``+ b`` with ``add_background``): ``(B, n_z, Y, X)`` → ``(B, 1, Y, X)``."""
        P = self.projector
        volume = self._volume(x, P.n_z)
        out = P(volume) if add_background else P.forward_project(volume)
        return out[:, None]

    def A_adjoint(self, y: torch.Tensor, **kwargs: Any) -> torch.Tensor:
        """``Hᵀ (gain · y)`` by the exact ``Ht``: ``(B, 1, Y, X)`` → ``(B, n_z, Y, X)``."""
        return self.projector.back_project(self._image(y))

    def forward(self, x: torch.Tensor, **kwargs: Any) -> torch.Tensor:
        """Simulated data ``sensor(noise(A x + b))``, ``(B, 1, Y, X)``."""
        return self.sensor(self.noise(self.A(x, add_background=True), **kwargs))
