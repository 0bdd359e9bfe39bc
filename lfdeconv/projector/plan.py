"""Per-depth kernel support: which depths reach which polyphase taps, so the GEMMs skip exact zeros.

:func:`depth_plan` orders the depths by how many taps they reach and gives each tap the
prefix of channels that may be nonzero (:class:`TapPrefix`), for the forward and the back weight.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from lfdeconv.core.voxel_grid import VoxelGrid
from lfdeconv.projector.taps import AxisTaps, axis_kernel_index, grid_taps, native_grid


@dataclass(frozen=True)
class TapPrefix:
    """Which part of each tap's ``(C_out, C_in)`` matrix of a tap-major weight may be nonzero.

    For tap ``(t_y, t_x)`` only the leading ``rows[i]`` output channels and ``cols[i]`` input
    channels (``i = t_y·T_x + t_x``) can hold nonzero weights; every other entry is an exact zero,
    so the GEMMs skip them (0 skips the tap). A superset of the nonzeros is always exact.
    """

    shape: tuple[int, int]
    rows: tuple[int, ...]
    cols: tuple[int, ...]

    def at(self, t_y: int, t_x: int) -> tuple[int, int]:
        """``(rows, cols)`` of the GEMM at tap ``(t_y, t_x)``: the active prefix of output and input channels."""
        i = t_y * self.shape[1] + t_x
        return self.rows[i], self.cols[i]

    def macs_per_column(self) -> int:
        """Multiply–accumulates per output column (one output block of one frame) of the GEMMs that run."""
        return sum(r * c for r, c in zip(self.rows, self.cols))

    @staticmethod
    def full(weight: torch.Tensor) -> "TapPrefix":
        """No skipping: every tap, every channel."""
        T_y, T_x, C_out, C_in = weight.shape
        return TapPrefix((T_y, T_x), (C_out,) * (T_y * T_x), (C_in,) * (T_y * T_x))


@dataclass(frozen=True)
class DepthPlan:
    """Per-depth kernel support of a projector's weights (exact: only exact zeros are skipped).

    ``order[j]`` is the depth held in depth slot ``j`` of the weights' channels: depths sorted by
    how many taps they reach, most first, so that at every tap the depths with any nonzero weight
    are a prefix of the slots. ``forward`` is the :class:`TapPrefix` of the forward weight
    (depths in the input channels) and ``back`` that of the back weight (depths in the output
    channels; ``None`` without one). Built by :func:`depth_plan`.
    """

    order: tuple[int, ...]
    forward: TapPrefix
    back: TapPrefix | None = None

    @property
    def identity(self) -> bool:
        """True where the depth slots keep the volume's depth order (a dense PSF)."""
        return self.order == tuple(range(len(self.order)))

    def to_slots(self, volume: torch.Tensor) -> torch.Tensor:
        """``(B, n_z, …)`` with depth ``z`` at index ``z`` → depth ``order[j]`` at index ``j``."""
        if self.identity:
            return volume
        return volume.index_select(1, torch.tensor(self.order, device=volume.device))

    def from_slots(self, volume: torch.Tensor) -> torch.Tensor:
        """The inverse of :meth:`to_slots`."""
        if self.identity:
            return volume
        inverse = [0] * len(self.order)
        for j, z in enumerate(self.order):
            inverse[z] = j
        return volume.index_select(1, torch.tensor(inverse, device=volume.device))


class PSFSupport(NamedTuple):
    """Per-depth nonzero support of ``H`` and of its exact transpose, from one pass over ``H`` (:func:`psf_support`).

    ``forward[z]`` ``(n_t, n_s)`` and ``back[z]`` ``(n_t', n_s')``: whether some class has an entry
    that counts at that kernel position (bool, CPU); ``subnormals``: how many nonzero entries of
    ``H`` are below the dtype's smallest normal number.
    """

    forward: torch.Tensor
    back: torch.Tensor | None
    subnormals: int


def _kernel_support(K: torch.Tensor, flush_below: float) -> torch.Tensor:
    """``(n_z, n_t, n_s)`` bool: the union over classes of each depth's counted kernel entries (min/max passes)."""
    n_z, c_y, c_x, n_t, n_s = K.shape
    Kd = K.detach()
    out = torch.empty((n_z, n_t, n_s), dtype=torch.bool)
    for z in range(n_z):
        flat = Kd[z].reshape(c_y * c_x, n_t * n_s)  # amax and amin: together 3.6x faster than aminmax here
        if flush_below > 0:  # entries below it count as the zeros they become in the weights
            support = (flat.amax(0) >= flush_below) | (flat.amin(0) <= -flush_below)
        else:
            support = (flat.amax(0) != 0) | (flat.amin(0) != 0)
        out[z] = support.view(n_t, n_s).cpu()
    return out


def _tap_activity(support: torch.Tensor, taps: tuple[AxisTaps, AxisTaps]) -> torch.Tensor:
    """``(n_z, T_y, T_x)`` bool from a kernel support ``(n_z, k_y, k_x)``: a tap is active where it reads a counted entry."""
    def reads(t: AxisTaps) -> torch.Tensor:  # (T, k): tap t reads kernel index j for some classes
        idx = axis_kernel_index(t).permute(2, 0, 1).reshape(t.n_taps, -1)
        r = torch.zeros(t.n_taps, t.k + 1, dtype=torch.float64)
        r.scatter_(1, idx, 1.0)
        return r[:, : t.k]

    Ry, Rx = reads(taps[0]), reads(taps[1])
    active = torch.empty((support.shape[0], taps[0].n_taps, taps[1].n_taps), dtype=torch.bool)
    for z in range(support.shape[0]):
        active[z] = (Ry @ support[z].to(torch.float64) @ Rx.T) > 0
    return active


def depth_tap_support(K: torch.Tensor, grid: VoxelGrid | None = None, *, forward: bool = True,
                      flush_below: float = 0.0) -> torch.Tensor:
    """``active[z, t_y, t_x]``: whether depth ``z`` of ``K`` has any nonzero weight at polyphase tap ``(t_y, t_x)``.

    ``K`` ``(n_z, c_y, c_x, n_t, n_s)`` is ``H`` (``forward``) or ``Ht``. Per depth, the union
    over classes of the nonzero kernel pixels (one min/max pass over ``K[z]``, no full-size
    temporaries; about one copy of ``K[z]`` in time) is mapped through the two axis index tables: a tap is active where some output
    and input class pair reads a nonzero pixel. Exact up to that union (a superset of the true
    support, never a subset). ``flush_below > 0``: entries of magnitude below it count as zeros,
    for weights whose subnormals are set to zero (:class:`~lfdeconv.LightFieldProjector` passes the
    dtype's smallest normal number), so that such a PSF gets the plan of its flushed self.
    Returns a bool tensor ``(n_z, T_y, T_x)`` on the CPU.
    """
    grid = native_grid(K) if grid is None else grid
    return _tap_activity(_kernel_support(K, flush_below), grid_taps(grid, tuple(K.shape[3:]), forward=forward))


def _inverse_rows(class_t: np.ndarray, kernel_t: np.ndarray, n_class: int, n_kernel: int) -> np.ndarray | None:
    """``(n_class, n_kernel)``: the transposed kernel index ``j'`` each source pair ``(N, J)`` lands at; None if not one."""
    n, j = np.nonzero((class_t >= 0) & (kernel_t >= 0))
    out = np.full((n_class, n_kernel), -1, np.int64)
    out[class_t[n, j], kernel_t[n, j]] = j
    hits = np.zeros((n_class, n_kernel), np.int64)
    np.add.at(hits, (class_t[n, j], kernel_t[n, j]), 1)
    return out if bool((hits == 1).all()) else None


def psf_support(H: torch.Tensor, grid: VoxelGrid | None = None, *, flush_below: float = 0.0) -> PSFSupport | None:
    """The :class:`PSFSupport` of ``H`` and its exact transpose in one compiled pass over ``H`` (no ``Ht`` built).

    The same masks as :func:`depth_tap_support` on ``H`` and on ``transpose_psf(H)`` take before
    mapping to taps (``flush_below`` likewise). ``None`` where the compiled pass does not apply (not
    a CPU float32/float64 tensor that needs no gradient): build ``Ht`` and use :func:`depth_plan`.
    """
    from lfdeconv.projector.weights import compiled_gather_applies
    from lfdeconv.transpose.gather import support_numba
    from lfdeconv.transpose.mapping import transpose_index

    grid = native_grid(H) if grid is None else grid
    if not compiled_gather_applies(H):
        return None
    n_z, n_y, n_x, n_t, n_s = (int(n) for n in H.shape)
    index = transpose_index(H.shape, lenslet_period=grid.period)
    row_back = _inverse_rows(index.class_y, index.kernel_y, n_y, n_t)
    col_back = _inverse_rows(index.class_x, index.kernel_x, n_x, n_s)
    if row_back is None or col_back is None:  # pragma: no cover - the exact mapping is a bijection
        return None
    H_np = H.detach().numpy()
    tiny = float(torch.finfo(H.dtype).tiny)
    fwd, back, subnormals = [], [], 0
    for z in range(n_z):
        f, b, count = support_numba(H_np[z], row_back, col_back, (index.out_shape.n_t, index.out_shape.n_s), flush_below, tiny)
        fwd.append(torch.from_numpy(f))
        back.append(torch.from_numpy(b))
        subnormals += count
    return PSFSupport(torch.stack(fwd), torch.stack(back), subnormals)


def depth_plan(H: torch.Tensor, grid: VoxelGrid | None = None, Ht: torch.Tensor | None = None, *,
               flush_below: float = 0.0, support: PSFSupport | None = None) -> DepthPlan:
    """The :class:`DepthPlan` of ``H`` (and of its transpose ``Ht`` for a back weight), from their supports.

    Depth slots are sorted by the number of taps each depth reaches (descending, stable, so a PSF
    whose depths all reach every tap keeps ``order = 0 … n_z − 1``); a tap's prefix is one more than
    the highest slot active there. Cost: one min/max pass over ``H`` (and ``Ht``). ``flush_below``:
    see :func:`depth_tap_support`. ``support`` (:func:`psf_support`, made with the same ``flush_below``)
    replaces those passes, and gives the back prefix without ``Ht``.
    """
    n_z, c_y, c_x = (int(n) for n in H.shape[:3])
    grid = native_grid(H) if grid is None else grid
    kernel = (int(H.shape[3]), int(H.shape[4]))
    if support is None:
        active = depth_tap_support(H, grid, forward=True, flush_below=flush_below)
    else:
        active = _tap_activity(support.forward, grid_taps(grid, kernel, forward=True))
    reach = active.flatten(1).sum(1)
    order = sorted(range(n_z), key=lambda z: -int(reach[z]))
    rank = torch.empty(n_z, dtype=torch.int64)
    rank[torch.tensor(order)] = torch.arange(n_z)

    def prefix(act: torch.Tensor) -> torch.Tensor:  # (T_y·T_x,) active depth slots per tap
        slots = torch.where(act, rank.view(-1, 1, 1) + 1, torch.zeros((), dtype=torch.int64))
        return slots.amax(0).flatten()

    n_pix = grid.period[0] * grid.period[1]
    n_vox = c_y * c_x
    p = prefix(active)
    shape = (int(active.shape[1]), int(active.shape[2]))
    fwd = TapPrefix(shape, tuple(n_pix * int(v > 0) for v in p), tuple(int(v) * n_vox for v in p))
    back = None
    act_b = None
    if Ht is not None:
        act_b = depth_tap_support(Ht, grid, forward=False, flush_below=flush_below)
    elif support is not None and support.back is not None:
        act_b = _tap_activity(support.back, grid_taps(grid, tuple(support.back.shape[1:]), forward=False))
    if act_b is not None:
        pb = prefix(act_b)
        back = TapPrefix((int(act_b.shape[1]), int(act_b.shape[2])), tuple(int(v) * n_vox for v in pb),
                         tuple(n_pix * int(v > 0) for v in pb))
    return DepthPlan(tuple(order), fwd, back)
