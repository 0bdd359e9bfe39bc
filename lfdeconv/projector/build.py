"""Building a projector's cached weights from ``H``: the depth plan, the forward weight and the back weight.

On the CPU in exact transpose mode no ``Ht`` is built: one compiled pass over ``H`` gives the
per-depth support of ``H`` and of ``Ht`` (:func:`~lfdeconv.projector.plan.psf_support`), and each
weight is gathered straight from ``H`` (:func:`~lfdeconv.projector.weights.polyphase_back_weight`
composes the transpose with the polyphase rearrangement). Elsewhere ``Ht`` is built as before.
"""
from __future__ import annotations

from typing import NamedTuple

import torch

from lfdeconv.core.voxel_grid import VoxelGrid
from lfdeconv.projector.plan import DepthPlan, depth_plan, psf_support
from lfdeconv.projector.weights import polyphase_back_weight, polyphase_weight
from lfdeconv.transpose.mapping import TransposeMode, transpose_index, transpose_psf


class CachedWeights(NamedTuple):
    """What :func:`build_weights` returns: the plan, the two weights (``back`` None for shared weights)
    and how many nonzero entries of ``H`` are subnormal (None where not counted)."""

    plan: DepthPlan
    forward: torch.Tensor
    back: torch.Tensor | None
    subnormals: int | None


def flush_level(H: torch.Tensor) -> float:
    """The magnitude below which a projector's weights are zeroed: the dtype's smallest normal number (0: none)."""
    return float(torch.finfo(H.dtype).tiny) if H.is_floating_point() else 0.0


def transposed_kernel(shape: tuple[int, ...], grid: VoxelGrid, transpose_mode: TransposeMode) -> tuple[int, int]:
    """``(n_t', n_s')`` of the ``Ht`` of a PSF of ``shape`` (from the transpose index alone; nothing is built)."""
    if transpose_mode == "prevedel":
        return int(shape[3]), int(shape[4])  # calcHt.m's Ht keeps H's shape
    out = transpose_index(tuple(shape), lenslet_period=grid.period).out_shape
    return out.n_t, out.n_s


def build_weights(H: torch.Tensor, grid: VoxelGrid, *, both: bool, transpose_mode: TransposeMode) -> CachedWeights:
    """The plan and the polyphase weights of the detached PSF ``H`` ``(n_z, s_y, s_x, n_t, n_s)``, depths in plan order.

    ``both``: also the back weight of ``Ht`` (``transpose_mode`` says which ``Ht``); else the forward
    weight alone, and a plan without a back prefix. Subnormal entries count as zeros in the plan.
    """
    flush = flush_level(H)
    support = psf_support(H, grid, flush_below=flush) if transpose_mode == "exact" else None
    Ht = None
    if support is None and (both or transpose_mode != "exact"):
        Ht = transpose_psf(H, transpose_mode=transpose_mode, lenslet_period=grid.period)
    subnormals = None if support is None else support.subnormals
    if support is not None and not both:
        support = support._replace(back=None)  # no back weight, no back prefix
    plan = depth_plan(H, grid, Ht if both else None, flush_below=flush, support=support)
    forward = polyphase_weight(H, depth_in_input=True, grid=grid, depth_order=plan.order)
    if not both:
        back = None
    elif Ht is None:
        back = polyphase_back_weight(H, grid, plan.order)
    else:
        back = polyphase_weight(Ht, depth_in_input=False, grid=grid, depth_order=plan.order)
    return CachedWeights(plan, forward, back, subnormals)
