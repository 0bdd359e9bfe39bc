"""The public pure-tensor projections: :func:`forward_project`, :func:`back_project`, :func:`back_project_shared`.

The forward model of docs/theory.md#the-forward-model (0-based, ``c_t = n_t // 2``, ``c_s = n_s // 2``)::

    f[Y, X] = Σ_{z,y,x} g[z, y, x] · K[z, y mod n_y, x mod n_x, Y − y + c_t, X − x + c_s]

is, after a space-to-depth of the volume (classes become channels), one ``conv2d`` (docs/theory.md#the-polyphase-projector);
the back projection of docs/theory.md#back-projection-with-ht with ``Ht`` has the same structure with image and volume
exchanged. All functions here are differentiable and device-agnostic; the weights come from
:func:`lfdeconv.projector.weights.polyphase_weight`.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from lfdeconv.core.voxel_grid import VoxelGrid, voxel_grid
from lfdeconv.projector.correlate import (
    choose_strategy,
    correlate_col2im,
    depth_to_space,
    polyphase_correlate,
    polyphase_correlate_adjoint,
    space_to_depth,
)
from lfdeconv.projector.plan import DepthPlan, TapPrefix
from lfdeconv.projector.taps import AxisTaps, grid_taps


def _polyphase_apply(
    x: torch.Tensor, weight: torch.Tensor, taps: tuple[AxisTaps, AxisTaps], out_shape: tuple[int, int],
    prefix: TapPrefix | None = None, strategy: str = "auto",
) -> torch.Tensor:
    """Shared body of both projections: ``x`` ``(B, C_in, V_y, V_x)`` on the input grid → ``(B, C_out, Y, X)``."""
    B, _, V_y, V_x = x.shape
    ty, tx = taps
    p_in = (ty.period_in, tx.period_in)
    Y, X = out_shape
    Ay, Ax = -(-V_y // p_in[0]), -(-V_x // p_in[1])  # input blocks
    By, Bx = -(-Y // ty.n), -(-X // tx.n)  # output blocks
    x = F.pad(x, (0, Ax * p_in[1] - V_x, 0, Ay * p_in[0] - V_y))  # zero outside the bounds
    x = space_to_depth(x, p_in)
    track = torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad)
    if strategy == "auto":
        strategy = choose_strategy(weight, B * By * Bx, track)
    if strategy == "col2im" and not track and weight.is_contiguous():
        # input block a reaches output block a + d, d = d_max − t: no padded copy of the input
        y = correlate_col2im(x, weight, TapPrefix.full(weight) if prefix is None else prefix,
                              (ty.d_max, tx.d_max), (By, Bx))
        return depth_to_space(y, (ty.n, tx.n))[:, :, :Y, :X]
    # block b of the output reads input blocks b − d_max … b − d_min; a negative pad crops blocks no output reads
    x = F.pad(x, (tx.d_max, Bx - Ax - tx.d_min, ty.d_max, By - Ay - ty.d_min))
    y = polyphase_correlate(x, weight, prefix, strategy)
    return depth_to_space(y, (ty.n, tx.n))[:, :, :Y, :X]  # nothing is recorded outside the image


def _grid(grid: VoxelGrid | None, period: tuple[int, int], forward: bool) -> VoxelGrid:
    """``grid``, or the one-grid model of ``period``; checks that ``period`` is the input's classes."""
    if grid is None:
        return voxel_grid(period)
    expected = grid.voxels if forward else grid.period
    if tuple(period) != tuple(expected):
        raise ValueError(f"period {tuple(period)} does not match the grid's {'voxels' if forward else 'pixels'} per lenslet {tuple(expected)}")
    return grid


def forward_project(
    volume: torch.Tensor,
    weight: torch.Tensor,
    period: tuple[int, int],
    kernel: tuple[int, int],
    *,
    grid: VoxelGrid | None = None,
    image_shape: tuple[int, int] | None = None,
    plan: DepthPlan | None = None,
    strategy: str = "auto",
) -> torch.Tensor:
    """docs/theory.md#the-forward-model without background: ``volume`` ``(B, n_z, V_y, V_x)`` → image ``(B, Y, X)``.

    ``weight`` is ``polyphase_weight(H, depth_in_input=True, grid=grid)``; ``period`` is ``H``'s
    classes (voxels per lenslet) and ``kernel`` its ``(n_t, n_s)``. ``image_shape`` defaults to the
    volume's shape on one grid and to ``grid.image_shape(volume)`` (the smallest image) otherwise.
    With ``plan`` (:func:`depth_plan`) the weight is built with ``depth_order=plan.order``, and
    each tap multiplies only the depths that reach it. ``strategy``: see :func:`polyphase_correlate`.
    """
    grid = _grid(grid, period, True)
    if image_shape is None:
        image_shape = grid.image_shape(tuple(volume.shape[-2:]))
    if plan is not None:
        volume = plan.to_slots(volume)
    return _polyphase_apply(volume, weight, grid_taps(grid, kernel, True), tuple(image_shape),
                            None if plan is None else plan.forward, strategy)[:, 0]


def back_project(
    image: torch.Tensor,
    weight: torch.Tensor,
    period: tuple[int, int],
    kernel: tuple[int, int],
    *,
    grid: VoxelGrid | None = None,
    volume_shape: tuple[int, int] | None = None,
    plan: DepthPlan | None = None,
    strategy: str = "auto",
) -> torch.Tensor:
    """docs/theory.md#back-projection-with-ht: ``image`` ``(B, Y, X)`` → volume ``(B, n_z, V_y, V_x)``.

    ``weight`` is ``polyphase_weight(Ht, depth_in_input=False, grid=grid)``; ``period`` is ``Ht``'s
    classes (pixels per lenslet) and ``kernel`` its ``(n_t', n_s')``. ``volume_shape`` defaults to
    ``grid.volume_shape(image)`` (the image's shape on one grid). With ``plan`` (built with ``Ht``)
    the weight is built with ``depth_order=plan.order`` and each tap computes only the depths it
    reaches. ``strategy``: see :func:`polyphase_correlate`.
    """
    grid = _grid(grid, period, False)
    if volume_shape is None:
        volume_shape = grid.volume_shape(tuple(image.shape[-2:]))
    out = _polyphase_apply(image[:, None], weight, grid_taps(grid, kernel, False), tuple(volume_shape),
                           None if plan is None else plan.back, strategy)
    return out if plan is None else plan.from_slots(out)


def back_project_shared(
    image: torch.Tensor,
    weight_forward: torch.Tensor,
    period: tuple[int, int],
    kernel: tuple[int, int],
    *,
    grid: VoxelGrid | None = None,
    volume_shape: tuple[int, int] | None = None,
    plan: DepthPlan | None = None,
) -> torch.Tensor:
    """docs/theory.md#back-projection-with-ht with the *forward* weight: the exact adjoint of :func:`forward_project`.

    ``image`` ``(B, Y, X)`` → volume ``(B, n_z, V_y, V_x)``. ``weight_forward``, ``period`` and
    ``kernel`` are those of :func:`forward_project` (``H``'s). Each step of the forward is undone
    by its adjoint (crop ↔ zero pad, ``depth_to_space`` ↔ ``space_to_depth``, the tap GEMMs ↔
    their transposes), so no back weight is stored: the back weight is, tap by tap, the
    transposed forward weight in reversed tap order. Equals :func:`back_project` with the
    weight of the exact ``Ht`` to rounding. ``plan``: that of :func:`forward_project` (its
    ``forward`` prefix and depth order).
    """
    grid = _grid(grid, period, True)
    if volume_shape is None:
        volume_shape = grid.volume_shape(tuple(image.shape[-2:]))
    ty, tx = grid_taps(grid, kernel, True)
    B, Y, X = image.shape
    V_y, V_x = volume_shape
    p_in = (ty.period_in, tx.period_in)
    Ay, Ax = -(-V_y // p_in[0]), -(-V_x // p_in[1])  # input blocks of the forward
    By, Bx = -(-Y // ty.n), -(-X // tx.n)  # its output blocks
    y = space_to_depth(F.pad(image[:, None], (0, Bx * tx.n - X, 0, By * ty.n - Y)), (ty.n, tx.n))
    x = polyphase_correlate_adjoint(y, weight_forward, None if plan is None else plan.forward)
    x = F.pad(x, (-tx.d_max, tx.d_min - (Bx - Ax), -ty.d_max, ty.d_min - (By - Ay)))  # the forward's pad, undone
    out = depth_to_space(x, p_in)[:, :, :V_y, :V_x]
    return out if plan is None else plan.from_slots(out)
