"""Polyphase taps: which kernel index joins an input class and an output class at each tap (docs/theory.md#the-polyphase-projector).

Per axis with period ``n``, kernel size ``k`` and centre ``c``: voxel ``p = a·n + m`` and
pixel ``q = b·n + u`` interact through tap ``d = b − a`` with kernel index ``d·n + u − m + c``, for
``d`` from ``d_min = −⌊(n − 1 + c)/n⌋`` to ``d_max = ⌊(k − 1 + n − 1 − c)/n⌋``. On a coarser voxel
grid the input classes sit at their anchors (:mod:`lfdeconv.core.voxel_grid`).
"""
from __future__ import annotations

from typing import NamedTuple

import torch

from lfdeconv.core.voxel_grid import VoxelGrid, voxel_grid


class AxisTaps(NamedTuple):
    """Polyphase tap range of one axis: output period ``n``, kernel size ``k``, taps ``d_min..d_max``.

    ``n_in`` is the input period (the kernel's classes) and ``anchors[m]`` the position of input
    class ``m`` on the output grid within its period (:mod:`lfdeconv.core.voxel_grid`); ``None`` means
    one grid, ``n_in = n`` and ``anchors[m] = m``.
    """

    n: int
    k: int
    d_min: int
    d_max: int
    n_in: int | None = None
    anchors: tuple[int, ...] | None = None

    @property
    def n_taps(self) -> int:
        """Taps along this axis, ``d_max − d_min + 1``."""
        return self.d_max - self.d_min + 1

    @property
    def period_in(self) -> int:
        """Classes of the input grid along this axis (the output's ``n`` on one grid)."""
        return self.n if self.n_in is None else self.n_in

    def anchor_list(self) -> tuple[int, ...]:
        """Pixel offset of each input class within the period (``0 … n − 1`` on one grid)."""
        return tuple(range(self.n)) if self.anchors is None else self.anchors


def axis_taps(period: int, kernel_size: int, *, n_in: int | None = None, anchors: tuple[int, ...] | None = None) -> AxisTaps:
    """Tap range of one axis (docs/theory.md#the-polyphase-projector), for input classes at ``anchors`` on an output grid of ``period``.

    Input ``p = a·n_in + m`` and output ``q = b·n + u`` interact through tap ``d = b − a`` at kernel
    index ``d·n + u − anchors[m] + c``; ``d_min = −⌊(n − 1 + c − min anchors)/n⌋`` and
    ``d_max = ⌊(k − 1 + max anchors − c)/n⌋``. Without ``anchors`` (one grid) these are docs/theory.md#the-polyphase-projector.
    """
    c = kernel_size // 2
    if anchors is None:
        lo, hi = 0, period - 1
    else:
        anchors = tuple(int(a) for a in anchors)
        lo, hi = min(anchors), max(anchors)
    d_min = -((period - 1 + c - lo) // period)
    d_max = (kernel_size - 1 + hi - c) // period
    return AxisTaps(period, kernel_size, d_min, d_max, n_in, anchors)


def grid_taps(grid: VoxelGrid, kernel: tuple[int, int], forward: bool) -> tuple[AxisTaps, AxisTaps]:
    """Row and column taps of the forward projection (``forward``: voxels → pixels, kernel of ``H``)
    or of the back projection (pixels → voxels, kernel of ``Ht``) on ``grid``."""
    out = []
    for axis, k in zip(grid, kernel):
        if axis.native:
            out.append(axis_taps(axis.period, k))
        elif forward:
            out.append(axis_taps(axis.period, k, n_in=axis.voxels, anchors=tuple(axis.voxel_anchors().tolist())))
        else:
            out.append(axis_taps(axis.voxels, k, n_in=axis.period, anchors=tuple(axis.pixel_anchors().tolist())))
    return out[0], out[1]


def axis_kernel_index(taps: AxisTaps) -> torch.Tensor:
    """``idx[u, m, t]``: kernel index for output class ``u``, input class ``m`` and conv2d tap ``t``.

    ``t`` runs in conv2d (cross-correlation) order, ``d = d_max − t``; entries outside the kernel
    point at index ``k`` (a zero pad).
    """
    n, k = taps.n, taps.k
    u = torch.arange(n).view(n, 1, 1)
    m = torch.tensor(taps.anchor_list(), dtype=torch.int64).view(1, -1, 1)
    d = taps.d_max - torch.arange(taps.n_taps).view(1, 1, -1)
    idx = d * n + u - m + k // 2
    return torch.where((idx >= 0) & (idx < k), idx, torch.full_like(idx, k))


def native_grid(K: torch.Tensor) -> VoxelGrid:
    """The one-grid model of a kernel ``K`` ``(n_z, c_y, c_x, n_t, n_s)``: one voxel per pixel, period ``(c_y, c_x)``."""
    return voxel_grid((int(K.shape[1]), int(K.shape[2])))
