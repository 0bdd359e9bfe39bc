"""The cached forward/back weights as one autograd pair: the gradient of each projection is the other.

:func:`forward_project_pair` and :func:`back_project_pair` run the exact back projector in the
backward pass instead of differentiating the tap loop, and keep no activations.
"""
from __future__ import annotations

import warnings
from typing import NamedTuple

import torch

from lfdeconv.core.voxel_grid import VoxelGrid, voxel_grid
from lfdeconv.projector.plan import DepthPlan
from lfdeconv.projector.projection import back_project, back_project_shared, forward_project


class PolyphasePair(NamedTuple):
    """The cached weights of one forward/back projector pair and the sizes they were built for.

    ``weight_forward`` is ``polyphase_weight(H, depth_in_input=True)`` with ``kernel = (n_t, n_s)``
    of ``H``; ``weight_back`` is ``polyphase_weight(Ht, depth_in_input=False)`` with ``kernel_t``
    of the exact ``Ht`` (so that :func:`back_project` with it is the adjoint of
    :func:`forward_project`), or ``None`` for shared weights (:func:`back_project_shared` with the
    forward weight). ``period`` is ``H``'s classes; ``grid`` the lateral grid (``None``: one voxel
    per pixel); ``plan`` the weights' :class:`DepthPlan` (``None``: depths in order, no skipping).
    """

    weight_forward: torch.Tensor
    weight_back: torch.Tensor | None
    period: tuple[int, int]
    kernel: tuple[int, int]
    kernel_t: tuple[int, int]
    grid: VoxelGrid | None = None
    plan: DepthPlan | None = None

    def resolved_grid(self) -> VoxelGrid:
        """The pair's voxel grid: the one given, else one voxel per pixel at the PSF's period."""
        return voxel_grid(self.period) if self.grid is None else self.grid


class _Project(torch.autograd.Function):
    """``H g`` whose vector–Jacobian product is ``Hᵀ`` by the exact ``Ht`` (and vice versa).

    Both operators are linear, so nothing is saved for the backward pass but the weights, which
    are the projector's own cached tensors (no copy, no shifted inputs), and the two shapes.
    """

    @staticmethod
    def forward(volume: torch.Tensor, pair: PolyphasePair, image_shape: tuple[int, int]) -> torch.Tensor:  # type: ignore[override]
        return forward_project(volume, pair.weight_forward, pair.period, pair.kernel, grid=pair.grid, image_shape=image_shape,
                               plan=pair.plan)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:  # type: ignore[override]
        ctx.pair = inputs[1]
        ctx.other_shape = tuple(inputs[0].shape[-2:])
        ctx.shape = inputs[2]

    @staticmethod
    def backward(ctx, grad_image: torch.Tensor):  # type: ignore[override]
        return _BackProject.apply(grad_image, ctx.pair, ctx.other_shape), None, None

    @staticmethod
    def jvp(ctx, tangent_volume: torch.Tensor, _tangent_pair=None, _tangent_shape=None) -> torch.Tensor:  # type: ignore[override]
        return _Project.apply(tangent_volume, ctx.pair, ctx.shape)  # linear: the JVP is the operator itself


class _BackProject(torch.autograd.Function):
    """``Hᵀ f`` by the exact ``Ht`` whose vector–Jacobian product is ``H``."""

    @staticmethod
    def forward(image: torch.Tensor, pair: PolyphasePair, volume_shape: tuple[int, int]) -> torch.Tensor:  # type: ignore[override]
        if pair.weight_back is None:  # shared weights: the adjoint of the forward weight's GEMMs
            return back_project_shared(image, pair.weight_forward, pair.period, pair.kernel, grid=pair.grid,
                                       volume_shape=volume_shape, plan=pair.plan)
        return back_project(image, pair.weight_back, pair.resolved_grid().period, pair.kernel_t, grid=pair.grid,
                            volume_shape=volume_shape, plan=pair.plan)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:  # type: ignore[override]
        ctx.pair = inputs[1]
        ctx.other_shape = tuple(inputs[0].shape[-2:])
        ctx.shape = inputs[2]

    @staticmethod
    def backward(ctx, grad_volume: torch.Tensor):  # type: ignore[override]
        return _Project.apply(grad_volume, ctx.pair, ctx.other_shape), None, None

    @staticmethod
    def jvp(ctx, tangent_image: torch.Tensor, _tangent_pair=None, _tangent_shape=None) -> torch.Tensor:  # type: ignore[override]
        return _BackProject.apply(tangent_image, ctx.pair, ctx.shape)


def forward_project_pair(volume: torch.Tensor, pair: PolyphasePair, image_shape: tuple[int, int] | None = None) -> torch.Tensor:
    """:func:`forward_project` whose gradient is :func:`back_project` with ``pair.weight_back``.

    ``volume`` ``(B, n_z, V_y, V_x)`` → image ``(B, Y, X)`` (``image_shape``; default as in
    :func:`forward_project`). The backward pass runs the exact back
    projector (the same kernels as Richardson–Lucy) instead of differentiating the tap loop, and
    keeps no activations. Twice differentiable (each direction's VJP is the other), and forward-mode
    (``torch.func.jvp``) gives the operator itself; ``vmap`` is not supported. The weights
    must not require grad: for gradients with respect to the PSF use :func:`forward_project`.
    """
    if image_shape is None:
        image_shape = pair.resolved_grid().image_shape(tuple(volume.shape[-2:]))
    return _Project.apply(volume, pair, tuple(int(n) for n in image_shape))


def back_project_pair(image: torch.Tensor, pair: PolyphasePair, volume_shape: tuple[int, int] | None = None) -> torch.Tensor:
    """:func:`back_project` whose gradient is :func:`forward_project`: image ``(B, Y, X)`` → volume ``(B, n_z, V_y, V_x)``."""
    if volume_shape is None:
        volume_shape = pair.resolved_grid().volume_shape(tuple(image.shape[-2:]))
    return _BackProject.apply(image, pair, tuple(int(n) for n in volume_shape))


def project_adjoint_pair(volume: torch.Tensor, pair: PolyphasePair, image_shape: tuple[int, int] | None = None) -> torch.Tensor:
    """Deprecated name of :func:`forward_project_pair`."""
    warnings.warn("project_adjoint_pair is deprecated; use forward_project_pair", DeprecationWarning, stacklevel=2)
    return forward_project_pair(volume, pair, image_shape)


def backproject_adjoint_pair(image: torch.Tensor, pair: PolyphasePair, volume_shape: tuple[int, int] | None = None) -> torch.Tensor:
    """Deprecated name of :func:`back_project_pair`."""
    warnings.warn("backproject_adjoint_pair is deprecated; use back_project_pair", DeprecationWarning, stacklevel=2)
    return back_project_pair(image, pair, volume_shape)
