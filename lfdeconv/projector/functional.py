"""Pure tensor kernels of the light-field projectors: polyphase weights and conv2d projection.

The forward model of SPEC §2 (0-based, ``c_t = n_t // 2``, ``c_s = n_s // 2``)::

    f[Y, X] = Σ_{z,y,x} g[z, y, x] · K[z, y mod n_y, x mod n_x, Y − y + c_t, X − x + c_s]

is, after a space-to-depth of the volume (classes become channels), one ``conv2d`` (SPEC §6).
Per axis with period ``n``, kernel size ``k`` and centre ``c``: voxel ``p = a·n + m`` and
pixel ``q = b·n + u`` interact through tap ``d = b − a`` with kernel index ``d·n + u − m + c``, for
``d`` from ``d_min = −⌊(n − 1 + c)/n⌋`` to ``d_max = ⌊(k − 1 + n − 1 − c)/n⌋``.

The back projection of SPEC §3 with ``Ht`` has the same structure with image and volume
exchanged, so one weight builder, :func:`polyphase_weight`, serves both directions. All
functions here are differentiable and device-agnostic.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np
import torch
import torch.nn.functional as F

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
        return self.d_max - self.d_min + 1

    @property
    def period_in(self) -> int:
        return self.n if self.n_in is None else self.n_in

    def anchor_list(self) -> tuple[int, ...]:
        return tuple(range(self.n)) if self.anchors is None else self.anchors


def axis_taps(period: int, kernel_size: int, *, n_in: int | None = None, anchors: tuple[int, ...] | None = None) -> AxisTaps:
    """Tap range of one axis (SPEC §6), for input classes at ``anchors`` on an output grid of ``period``.

    Input ``p = a·n_in + m`` and output ``q = b·n + u`` interact through tap ``d = b − a`` at kernel
    index ``d·n + u − anchors[m] + c``; ``d_min = −⌊(n − 1 + c − min anchors)/n⌋`` and
    ``d_max = ⌊(k − 1 + max anchors − c)/n⌋``. Without ``anchors`` (one grid) these are SPEC §6.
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


def _axis_kernel_index(taps: AxisTaps) -> torch.Tensor:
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


def _native_grid(K: torch.Tensor) -> VoxelGrid:
    return voxel_grid((int(K.shape[1]), int(K.shape[2])))


def _compiled_gather_applies(K: torch.Tensor) -> bool:
    """The compiled gather serves CPU tensors of numba's dtypes that need no gradient."""
    from lfdeconv.transpose.gather import numba_supports

    return (K.device.type == "cpu" and not K.requires_grad and not K.is_conj() and not K.is_neg()
            and K.dtype in (torch.float32, torch.float64) and numba_supports(np.empty(0, dtype=K.numpy().dtype)))


def _polyphase_weight_compiled(K: torch.Tensor, depth_in_input: bool, iy: torch.Tensor, ix: torch.Tensor,
                               sizes: tuple[int, int, int, int], order: Sequence[int] | None) -> torch.Tensor:
    """:func:`polyphase_weight` by the compiled gather (same values, written once, no temporaries)."""
    from lfdeconv.transpose.gather import polyphase_gather_numba

    n_z, c_y, c_x, n_t, n_s = K.shape
    T_y, T_x, o_y, o_x = sizes
    iy_np = np.where(iy.numpy() >= n_t, -1, iy.numpy()).astype(np.int64)  # the zero pad becomes -1
    ix_np = np.where(ix.numpy() >= n_s, -1, ix.numpy()).astype(np.int64)
    K_np = K.detach().numpy()
    if depth_in_input:
        w = np.empty((T_y, T_x, o_y, o_x, n_z, c_y, c_x), dtype=K_np.dtype)
        view = w
    else:  # each tap's matrix stored transposed, (C_in, C_out) = (c_y, c_x, n_z, o_y, o_x)
        w = np.empty((T_y, T_x, c_y, c_x, n_z, o_y, o_x), dtype=K_np.dtype)
        view = w.transpose(0, 1, 5, 6, 4, 2, 3)  # indexed (t_y, t_x, o_y, o_x, z, m_y, m_x)
    if order is None:
        polyphase_gather_numba(K_np, view, iy_np, ix_np)
    else:  # slot j holds depth order[j]: one depth at a time, no permuted copy of K
        for j, z in enumerate(order):
            polyphase_gather_numba(K_np[z : z + 1], view[:, :, :, :, j : j + 1], iy_np, ix_np)
    if depth_in_input:
        return torch.from_numpy(w).reshape(T_y, T_x, o_y * o_x, n_z * c_y * c_x)
    return torch.from_numpy(w).reshape(T_y, T_x, c_y * c_x, n_z * o_y * o_x).transpose(2, 3)


def polyphase_weight(K: torch.Tensor, depth_in_input: bool, grid: VoxelGrid | None = None,
                     depth_order: Sequence[int] | None = None) -> torch.Tensor:
    """The conv2d weight of the polyphase form of ``K`` (a PSF ``H`` or a transposed PSF ``Ht``).

    Parameters
    ----------
    K : tensor ``(n_z, c_y, c_x, n_t, n_s)``
        ``H`` (``c = s`` voxel classes) or ``Ht`` (``c = N`` pixel classes).
    depth_in_input : bool
        ``True`` for the forward projector (depths stack into the *input* channels):
        weight ``(T_y, T_x, N_y·N_x, n_z·s_y·s_x)``. ``False`` for the back projector (depths
        stack into the *output* channels): weight ``(T_y, T_x, n_z·s_y·s_x, N_y·N_x)``.
        The layout is tap-major, one ``(C_out, C_in)`` matrix per tap; ``weight.permute(2, 3, 0, 1)``
        is the ordinary ``conv2d`` weight.
    grid : VoxelGrid, optional
        The lateral grid; ``None`` means one voxel per pixel (``s = N`` = ``K``'s classes).
    depth_order : sequence of int, optional
        Depth slot ``j`` of the channels holds depth ``depth_order[j]`` (a permutation; see
        :class:`DepthPlan`). ``None``: depth ``z`` in slot ``z``.

    The back weight (``depth_in_input=False``) stores each tap's matrix transposed in memory
    (``weight.transpose(2, 3)`` is contiguous), so that the taps of one row concatenate along
    the GEMM's inner dimension (:func:`polyphase_correlate`'s im2col strategy); its shape and
    values are as documented.

    Peak memory: the weight plus one class row of ``K`` (``|K| / c_y``, zero-padded); a separable
    gather from two small index tables, about 3× faster than one broadcast 7-D index and no
    full-size index tensor (``scripts/bench_projector.py`` reports the build time against a copy).
    """
    n_z, c_y, c_x, n_t, n_s = K.shape
    grid = _native_grid(K) if grid is None else grid
    expected = grid.voxels if depth_in_input else grid.period
    if (c_y, c_x) != tuple(expected):
        what = "voxel classes (voxels per lenslet)" if depth_in_input else "pixel classes (pixels per lenslet)"
        raise ValueError(f"the kernel has {c_y} × {c_x} classes but the grid has {expected[0]} × {expected[1]} {what}")
    ty, tx = grid_taps(grid, (n_t, n_s), forward=depth_in_input)
    # A separable gather: w[t_y, t_x, u_y, u_x, z, m_y, m_x] = K[z, m_y, m_x, iy[t_y, u_y, m_y], ix[t_x, u_x, m_x]],
    # one input class (m_y, m_x) at a time from the two small index tables (never a full-size index).
    iy = _axis_kernel_index(ty).to(K.device).permute(2, 0, 1)  # (t_y, u_y, m_y); index n_t is a zero pad
    ix = _axis_kernel_index(tx).to(K.device).permute(2, 0, 1)  # (t_x, u_x, m_x); index n_s is a zero pad
    T_y, T_x, o_y, o_x = ty.n_taps, tx.n_taps, ty.n, tx.n  # taps and output classes
    order = _checked_order(depth_order, n_z)
    if _compiled_gather_applies(K):
        return _polyphase_weight_compiled(K, depth_in_input, iy, ix, (T_y, T_x, o_y, o_x), order)
    if depth_in_input:
        w = K.new_empty((T_y, T_x, o_y, o_x, n_z, c_y, c_x))

        def block(my: int, mx: int) -> torch.Tensor:  # (T_y, T_x, o_y, o_x, n_z) view into w
            return w[:, :, :, :, :, my, mx]
    else:  # tap matrices stored transposed: (T_y, T_x, c_y, c_x, n_z, o_y, o_x)
        w = K.new_empty((T_y, T_x, c_y, c_x, n_z, o_y, o_x))

        def block(my: int, mx: int) -> torch.Tensor:
            return w[:, :, my, mx].permute(0, 1, 3, 4, 2)
    order_t = None if order is None else torch.tensor(order, dtype=torch.int64, device=K.device)
    for my in range(c_y):
        Km = K[:, my] if order_t is None else K[:, my].index_select(0, order_t)  # one class row, slots in order
        rows = F.pad(Km, (0, 1, 0, 1)).index_select(2, iy[:, :, my].reshape(-1))  # (n_z, c_x, T_y·o_y, n_s+1)
        for mx in range(c_x):
            taps = rows[:, mx].index_select(2, ix[:, :, mx].reshape(-1))  # (n_z, T_y·o_y, T_x·o_x)
            block(my, mx).copy_(taps.view(n_z, T_y, o_y, T_x, o_x).permute(1, 3, 2, 4, 0))
    if depth_in_input:
        return w.reshape(T_y, T_x, o_y * o_x, n_z * c_y * c_x)
    return w.reshape(T_y, T_x, c_y * c_x, n_z * o_y * o_x).transpose(2, 3)


def _checked_order(depth_order: Sequence[int] | None, n_z: int) -> tuple[int, ...] | None:
    """``depth_order`` as a tuple (``None`` for none or the identity); a permutation of ``range(n_z)``."""
    if depth_order is None:
        return None
    order = tuple(int(z) for z in depth_order)
    if sorted(order) != list(range(n_z)):
        raise ValueError(f"depth_order must be a permutation of 0 … {n_z - 1}, got {order}")
    return None if order == tuple(range(n_z)) else order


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
    n_z, c_y, c_x, n_t, n_s = K.shape
    grid = _native_grid(K) if grid is None else grid
    ty, tx = grid_taps(grid, (n_t, n_s), forward=forward)

    def reads(taps: AxisTaps, k: int) -> torch.Tensor:  # (T, k): tap t reads kernel index j for some classes
        idx = _axis_kernel_index(taps).permute(2, 0, 1).reshape(taps.n_taps, -1)
        r = torch.zeros(taps.n_taps, k + 1, dtype=torch.float64)
        r.scatter_(1, idx, 1.0)
        return r[:, :k]

    Ry, Rx = reads(ty, n_t), reads(tx, n_s)
    Kd = K.detach()
    active = torch.empty((n_z, ty.n_taps, tx.n_taps), dtype=torch.bool)
    for z in range(n_z):
        flat = Kd[z].reshape(c_y * c_x, n_t * n_s)  # amax and amin: together 3.6x faster than aminmax here
        if flush_below > 0:  # entries below it count as the zeros they become in the weights
            support = (flat.amax(0) >= flush_below) | (flat.amin(0) <= -flush_below)
        else:
            support = (flat.amax(0) != 0) | (flat.amin(0) != 0)
        support = support.view(n_t, n_s).to("cpu", torch.float64)
        active[z] = (Ry @ support @ Rx.T) > 0
    return active


def depth_plan(H: torch.Tensor, grid: VoxelGrid | None = None, Ht: torch.Tensor | None = None, *,
               flush_below: float = 0.0) -> DepthPlan:
    """The :class:`DepthPlan` of ``H`` (and of its transpose ``Ht`` for a back weight), from their supports.

    Depth slots are sorted by the number of taps each depth reaches (descending, stable, so a PSF
    whose depths all reach every tap keeps ``order = 0 … n_z − 1``); a tap's prefix is one more than
    the highest slot active there. Cost: one min/max pass over ``H`` (and ``Ht``). ``flush_below``:
    see :func:`depth_tap_support`.
    """
    n_z, c_y, c_x = (int(n) for n in H.shape[:3])
    grid = _native_grid(H) if grid is None else grid
    active = depth_tap_support(H, grid, forward=True, flush_below=flush_below)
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
    if Ht is not None:
        act_b = depth_tap_support(Ht, grid, forward=False, flush_below=flush_below)
        pb = prefix(act_b)
        back = TapPrefix((int(act_b.shape[1]), int(act_b.shape[2])), tuple(int(v) * n_vox for v in pb),
                         tuple(n_pix * int(v > 0) for v in pb))
    return DepthPlan(tuple(order), fwd, back)


#: GEMM strategy rule, from ``scripts/bench_projector.py --table`` and ``--psf`` (one thread): the
#: im2col GEMM (a row's taps concatenated along the inner dimension) wins where one tap's GEMM is
#: below about 1.2e8 multiply–accumulates, or where its inner dimension ``C_in`` is short (below
#: 100: each per-tap GEMM then reads and writes its whole output for few multiply–accumulates; the
#: vesicle's 47-depth back projection at 8 pixels per lenslet). Elsewhere (periods 10–19, 40–60
#: lenslets) both are within the noise of a shared machine or per-tap is ahead (0.83 against 0.75
#: at period 11, 40 lenslets), and per-tap copies nothing.
IM2COL_MAX_TAP_MACS = 1.2e8
IM2COL_MAX_INNER = 100
#: Elements of im2col scratch (16 MB in float32): the copied columns of a run of taps.
IM2COL_SCRATCH_ELEMENTS = 1 << 22

#: The forward's rule: its per-tap GEMMs have only the ``N²`` pixel classes as rows; col2im
#: (:func:`_correlate_col2im`) stacks a run of taps' matrices into one tall GEMM over the input's
#: columns. It measured faster than the per-tap GEMMs at every period and size tried (5–19 pixels
#: per lenslet, 10–60 lenslets, the 47-depth vesicle PSF: 0.77–0.90 of their time at the larger
#: sizes), so it is taken wherever one tap's block fits the scratch.

STRATEGIES = ("auto", "tap", "im2col", "col2im")


def _choose_strategy(weight: torch.Tensor, columns: int, track: bool) -> str:
    """The GEMM form for ``weight`` and ``columns`` output (or input) blocks of all frames.

    A weight whose tap matrices are stored transposed (the back weight) takes ``"im2col"`` where
    it wins; a row-major one (the forward weight) takes ``"col2im"`` where it wins; else, and
    under autograd, ``"tap"``.
    """
    T_y, T_x, C_out, C_in = weight.shape
    if track:
        return "tap"
    if weight.is_contiguous():
        return "tap" if C_out * columns > IM2COL_SCRATCH_ELEMENTS else "col2im"  # one tap's block must fit the scratch
    if not weight.transpose(2, 3).is_contiguous() or columns * C_in > IM2COL_SCRATCH_ELEMENTS:
        return "tap"
    return "im2col" if C_in < IM2COL_MAX_INNER or C_out * C_in * columns < IM2COL_MAX_TAP_MACS else "tap"


def _tap_runs(rows: Sequence[int], max_len: int) -> list[tuple[int, int, int]]:
    """Consecutive taps ``(t0, t1, r)`` of one tap row to fuse into one GEMM with ``r`` output rows.

    Inactive taps (``rows == 0``) are skipped; a run's ``r`` is the largest of its taps (a
    superset, exact), and a run grows only while that multiplies at most 1/8 more zeros.
    """
    runs, t, n = [], 0, len(rows)
    while t < n:
        if rows[t] == 0:
            t += 1
            continue
        t1, r, total = t + 1, rows[t], rows[t]
        while t1 < n and t1 - t < max_len and rows[t1] > 0 and max(r, rows[t1]) * (t1 - t + 1) <= 1.125 * (total + rows[t1]):
            r, total, t1 = max(r, rows[t1]), total + rows[t1], t1 + 1
        runs.append((t, t1, r))
        t = t1
    return runs


def _correlate_im2col(x: torch.Tensor, weight: torch.Tensor, prefix: TapPrefix) -> torch.Tensor:
    """:func:`polyphase_correlate` as one GEMM per run of taps of a tap row (im2col, output channel-last).

    ``out^T (B·A, C_out) += col (B·A, c·C_in) @ W (c·C_in, C_out)``: ``col`` holds the ``c`` taps'
    shifted input windows side by side (a copy of ``1/C_out`` of the GEMM's work) and ``W`` is a
    view of the weight, whose tap matrices are stored transposed. Where every tap's window fits
    the scratch and the taps' output prefixes differ little, all taps are one GEMM
    (``K = T_y·T_x·C_in``): small images at small periods, whose per-row GEMMs are too small to
    keep two cores busy. Scratch ≤ :data:`IM2COL_SCRATCH_ELEMENTS` (at least one tap's window).
    """
    B, C_in, Hp, Wp = x.shape
    T_y, T_x, C_out, _ = weight.shape
    A_y, A_x = Hp - T_y + 1, Wp - T_x + 1
    M = B * A_y * A_x
    wT = weight.transpose(2, 3)  # (T_y, T_x, C_in, C_out), contiguous
    xc = x.permute(0, 2, 3, 1).contiguous()  # channel-last (B, Hp, Wp, C_in)
    out = x.new_zeros((B, A_y, A_x, C_out))
    o2 = out.view(M, C_out)
    rows_all = prefix.rows
    r_max = max(rows_all)
    if r_max == 0:
        return out.permute(0, 3, 1, 2)
    if M * C_in * T_y * T_x <= IM2COL_SCRATCH_ELEMENTS and 8 * sum(rows_all) >= 7 * r_max * len(rows_all):
        # small problems: every tap in one GEMM (K = T·C_in), when that multiplies ≤ 1/8 more zeros
        src = xc.as_strided((B, A_y, A_x, T_y, T_x, C_in), (Hp * Wp * C_in, Wp * C_in, C_in, Wp * C_in, C_in, 1),
                            xc.storage_offset())
        col = src.contiguous()
        o2[:, :r_max].addmm_(col.view(M, T_y * T_x * C_in), wT.reshape(T_y * T_x * C_in, C_out)[:, :r_max])
        return out.permute(0, 3, 1, 2)
    max_len = max(1, min(T_x, IM2COL_SCRATCH_ELEMENTS // max(1, M * C_in)))
    scratch = x.new_empty(M * C_in * max_len)
    strides = (Hp * Wp * C_in, Wp * C_in, C_in, C_in, 1)
    for t_y in range(T_y):
        rows = [prefix.at(t_y, t)[0] for t in range(T_x)]
        for t0, t1, r in _tap_runs(rows, max_len):
            c = t1 - t0
            src = xc.as_strided((B, A_y, A_x, c, C_in), strides, xc.storage_offset() + (t_y * Wp + t0) * C_in)
            col = scratch[: M * c * C_in].view(B, A_y, A_x, c, C_in)
            col.copy_(src)
            o2[:, :r].addmm_(col.view(M, c * C_in), wT[t_y, t0:t1].reshape(c * C_in, C_out)[:, :r])
    return out.permute(0, 3, 1, 2)


def _tap_sum_applies(out: torch.Tensor) -> bool:
    """The compiled shifted sum serves CPU float32/float64 tensors outside autograd."""
    from lfdeconv.projector.tapsum import tap_sum_supports

    return out.device.type == "cpu" and not out.requires_grad and tap_sum_supports(np.empty(0, dtype=out.numpy().dtype))


def _correlate_col2im(x: torch.Tensor, weight: torch.Tensor, prefix: TapPrefix, offset: tuple[int, int] = (0, 0),
                      out_blocks: tuple[int, int] | None = None) -> torch.Tensor:
    """``out[b, :, p] = Σ_t W_t · x[b, :, p + t − offset]`` as one tall GEMM per run of taps (col2im).

    ``x`` ``(B, C_in, A_y, A_x)``, a row-major tap-major ``weight`` ``(T_y, T_x, C_out, C_in)``
    (contiguous) → ``(B, C_out, O_y, O_x)``; ``out_blocks`` defaults to the 'valid' size
    ``A − T + 1`` (then, with ``offset = 0``, this is :func:`polyphase_correlate`). A run of ``c``
    consecutive taps is one GEMM ``Z (c·C_out, B·A) = W (c·C_out, C_in) @ X (C_in, B·A)`` over
    every input position of every frame; each tap's block of ``Z`` is then added, shifted, to the
    output (``1/C_in`` of the GEMM's work). Input positions that a tap maps outside the output are
    multiplied and dropped, as the per-tap form multiplies the zero padding. Scratch ≤
    :data:`IM2COL_SCRATCH_ELEMENTS` (at least one tap's block). The forward projector's small
    periods have few output rows per tap (``N²``), which this stacks into one tall matrix.
    """
    B, C_in, A_y, A_x = x.shape
    T_y, T_x, C_out, _ = weight.shape
    O_y, O_x = (A_y - T_y + 1, A_x - T_x + 1) if out_blocks is None else out_blocks
    off_y, off_x = offset
    n_cols = B * A_y * A_x
    X = x.permute(1, 0, 2, 3).reshape(C_in, n_cols)  # (C_in, B·A_y·A_x), a copy
    W = weight.view(T_y * T_x * C_out, C_in)
    T = T_y * T_x
    out = x.new_zeros((C_out, B, max(O_y, 0), max(O_x, 0)))
    max_len = max(1, min(T, IM2COL_SCRATCH_ELEMENTS // max(1, C_out * n_cols)))
    scratch = x.new_empty(max_len * C_out * n_cols)
    compiled = _tap_sum_applies(out)
    if compiled:
        from lfdeconv.projector.tapsum import tap_sum_numba

        rows_np = np.asarray(prefix.rows, dtype=np.int64)
        out_np = out.numpy()
    for t0, t1, c in _tap_runs(prefix.cols, max_len):
        n = t1 - t0
        Z = scratch[: n * C_out * n_cols].view(n * C_out, n_cols)
        torch.mm(W[t0 * C_out : t1 * C_out, :c], X[:c], out=Z)
        if compiled:  # one compiled pass adds every tap of the run
            tap_sum_numba(Z.numpy().reshape(n, C_out, B, A_y, A_x), out_np, rows_np, t0, T_x, offset)
            continue
        Z5 = Z.view(n, C_out, B, A_y, A_x)
        for i in range(n):
            t_y, t_x = divmod(t0 + i, T_x)
            r = prefix.rows[t0 + i]
            # input a lands on output p = a + offset − t, kept where 0 ≤ p < O
            ay0, ay1 = max(0, t_y - off_y), min(A_y, O_y + t_y - off_y)
            ax0, ax1 = max(0, t_x - off_x), min(A_x, O_x + t_x - off_x)
            if r == 0 or ay1 <= ay0 or ax1 <= ax0:
                continue
            py, px = ay0 + off_y - t_y, ax0 + off_x - t_x
            out[:r, :, py : py + ay1 - ay0, px : px + ax1 - ax0] += Z5[i, :r, :, ay0:ay1, ax0:ax1]
    return out.permute(1, 0, 2, 3)


def polyphase_correlate(x: torch.Tensor, weight: torch.Tensor, prefix: TapPrefix | None = None,
                        strategy: str = "auto") -> torch.Tensor:
    """Multichannel 2-D cross-correlation (``conv2d`` semantics, 'valid') as tap GEMMs.

    ``x`` ``(B, C_in, A_y + T_y − 1, A_x + T_x − 1)`` and tap-major ``weight``
    ``(T_y, T_x, C_out, C_in)`` → ``(B, C_out, A_y, A_x)``. Equal to
    ``F.conv2d(x, weight.permute(2, 3, 0, 1))``. ``prefix`` (:class:`TapPrefix`) says which
    leading channels of each tap may be nonzero; the rest (exact zeros) are not multiplied.

    ``strategy``: ``"tap"`` runs one GEMM per tap and batch item; each column shift is copied
    once and every row shift of it is a zero-copy strided view. ``"im2col"`` (a weight whose tap
    matrices are stored transposed, as :func:`polyphase_weight`'s back weight) concatenates runs
    of a row's taps along the inner dimension into one GEMM over every frame's columns, for the
    small per-tap GEMMs of small periods and small images. ``"col2im"`` (a contiguous weight, as
    the forward weight) stacks a run of taps' matrices into one tall GEMM over the input's columns
    and adds each tap's block, shifted, to the output (:func:`_correlate_col2im`). ``"auto"``
    picks by :func:`_choose_strategy`. Differentiable (autograd always takes the per-tap form).
    """
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
    B, C_in, Hp, Wp = x.shape
    T_y, T_x, C_out, _ = weight.shape
    A_y, A_x = Hp - T_y + 1, Wp - T_x + 1
    track = torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad)
    if strategy == "auto":
        strategy = _choose_strategy(weight, B * A_y * A_x, track)
    if prefix is None or track:  # autograd: every tap in full (the skipped entries are zeros anyway)
        prefix = TapPrefix.full(weight)
    if strategy == "im2col" and not track:
        if not weight.transpose(2, 3).is_contiguous():
            raise ValueError("strategy='im2col' needs a weight whose tap matrices are stored transposed "
                             "(weight.transpose(2, 3).is_contiguous()); use strategy='tap' or 'auto'")
        return _correlate_im2col(x, weight, prefix)
    if strategy == "col2im" and not track:
        if not weight.is_contiguous():
            raise ValueError("strategy='col2im' needs a contiguous (row-major) tap-major weight, as "
                             "polyphase_weight's forward weight; use strategy='tap' or 'auto'")
        return _correlate_col2im(x, weight, prefix)
    out = x.new_zeros((B, C_out, A_y * A_x))
    for t_x in range(T_x):
        used = max(prefix.at(t_y, t_x)[1] for t_y in range(T_y))  # input channels any tap of this column reads
        if used == 0:
            continue
        shifted = x[:, :used, :, t_x : t_x + A_x].contiguous()  # (B, used, Hp, A_x)
        flat = shifted.view(B, used, Hp * A_x)
        for t_y in range(T_y):
            r, c = prefix.at(t_y, t_x)
            if r == 0 or c == 0:
                continue
            rows = flat[:, :c, t_y * A_x : (t_y + A_y) * A_x]  # rows t_y .. t_y + A_y − 1, a view
            w = weight[t_y, t_x, :r, :c]
            if track:
                out = out + torch.matmul(w, rows)
            else:  # accumulate in place, one GEMM per batch item (a stride-0 batched GEMM is slow)
                for b in range(B):
                    out[b, :r].addmm_(w, rows[b])
    return out.view(B, C_out, A_y, A_x)


def space_to_depth(x: torch.Tensor, period: tuple[int, int]) -> torch.Tensor:
    """``(B, C, A_y·n_y, A_x·n_x)`` → ``(B, C·n_y·n_x, A_y, A_x)``; channel ``(c, m_y, m_x)`` holds class ``(m_y, m_x)``."""
    B, C, Yp, Xp = x.shape
    n_y, n_x = period
    x = x.reshape(B, C, Yp // n_y, n_y, Xp // n_x, n_x).permute(0, 1, 3, 5, 2, 4)
    return x.reshape(B, C * n_y * n_x, Yp // n_y, Xp // n_x)


def depth_to_space(x: torch.Tensor, period: tuple[int, int]) -> torch.Tensor:
    """Inverse of :func:`space_to_depth`: ``(B, C·n_y·n_x, A_y, A_x)`` → ``(B, C, A_y·n_y, A_x·n_x)``."""
    B, Cc, Ay, Ax = x.shape
    n_y, n_x = period
    C = Cc // (n_y * n_x)
    x = x.reshape(B, C, n_y, n_x, Ay, Ax).permute(0, 1, 4, 2, 5, 3)
    return x.reshape(B, C, Ay * n_y, Ax * n_x)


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
        strategy = _choose_strategy(weight, B * By * Bx, track)
    if strategy == "col2im" and not track and weight.is_contiguous():
        # input block a reaches output block a + d, d = d_max − t: no padded copy of the input
        y = _correlate_col2im(x, weight, TapPrefix.full(weight) if prefix is None else prefix,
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
    """SPEC §2 without background: ``volume`` ``(B, n_z, V_y, V_x)`` → image ``(B, Y, X)``.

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
    """SPEC §3: ``image`` ``(B, Y, X)`` → volume ``(B, n_z, V_y, V_x)``.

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


def polyphase_correlate_adjoint(y: torch.Tensor, weight: torch.Tensor, prefix: TapPrefix | None = None) -> torch.Tensor:
    """The adjoint of :func:`polyphase_correlate` with the same tap-major ``weight`` ``(T_y, T_x, C_out, C_in)``.

    ``y`` ``(B, C_out, A_y, A_x)`` → ``(B, C_in, A_y + T_y − 1, A_x + T_x − 1)``: each tap's
    transposed matrix (a view, never a copy) accumulates into the input window it read. One
    GEMM per tap and batch item, like the forward; ``prefix`` skips the same exact zeros.
    """
    B, C_out, A_y, A_x = y.shape
    T_y, T_x, _, C_in = weight.shape
    if prefix is None:
        prefix = TapPrefix.full(weight)
    Hp = A_y + T_y - 1
    x = y.new_zeros((B, C_in, Hp, A_x + T_x - 1))
    flat = y.reshape(B, C_out, A_y * A_x)
    acc = y.new_empty((B, C_in, Hp * A_x))  # one column shift, all row shifts
    for t_x in range(T_x):
        used = max(prefix.at(t_y, t_x)[1] for t_y in range(T_y))
        if used == 0:
            continue
        acc[:, :used].zero_()
        for t_y in range(T_y):
            r, c = prefix.at(t_y, t_x)
            if r == 0 or c == 0:
                continue
            w_t = weight[t_y, t_x, :r, :c].T
            for b in range(B):
                acc[b, :c, t_y * A_x : (t_y + A_y) * A_x].addmm_(w_t, flat[b, :r])
        x[:, :used, :, t_x : t_x + A_x] += acc[:, :used].view(B, used, Hp, A_x)
    return x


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
    """SPEC §3 with the *forward* weight: the exact adjoint of :func:`forward_project`.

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


def project_adjoint_pair(volume: torch.Tensor, pair: PolyphasePair, image_shape: tuple[int, int] | None = None) -> torch.Tensor:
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


def backproject_adjoint_pair(image: torch.Tensor, pair: PolyphasePair, volume_shape: tuple[int, int] | None = None) -> torch.Tensor:
    """:func:`back_project` whose gradient is :func:`forward_project`: image ``(B, Y, X)`` → volume ``(B, n_z, V_y, V_x)``."""
    if volume_shape is None:
        volume_shape = pair.resolved_grid().volume_shape(tuple(image.shape[-2:]))
    return _BackProject.apply(image, pair, tuple(int(n) for n in volume_shape))


def _direct_anchors(grid: VoxelGrid | None, n_classes: tuple[int, int], forward: bool):
    if grid is None:
        grid = voxel_grid(n_classes)
    if forward:
        return grid, [(a.period, a.voxels, a.voxel_anchors()) for a in grid]
    return grid, [(a.voxels, a.period, a.pixel_anchors()) for a in grid]


def forward_project_direct(
    volume: torch.Tensor, H: torch.Tensor, *, grid: VoxelGrid | None = None, image_shape: tuple[int, int] | None = None
) -> torch.Tensor:
    """The definition of SPEC §2 as an explicit sum over voxels (slow; a reference for tests).

    ``volume`` ``(n_z, V_y, V_x)``, ``H`` ``(n_z, s_y, s_x, n_t, n_s)`` → image ``(Y, X)``: voxel
    ``v`` adds ``g[v] · H[v mod s]`` with the kernel centre on its anchor pixel ``P(v)``
    (:mod:`lfdeconv.core.voxel_grid`; on one grid ``P(v) = v``).
    """
    n_z, V_y, V_x = volume.shape
    _, n_y, n_x, n_t, n_s = H.shape
    grid, ((Ny, sy, oy), (Nx, sx, ox)) = _direct_anchors(grid, (n_y, n_x), True)
    Y, X = grid.image_shape((V_y, V_x)) if image_shape is None else image_shape
    c_t, c_s = n_t // 2, n_s // 2
    image = volume.new_zeros(max(Y, Ny * -(-V_y // sy)) + 2 * n_t, max(X, Nx * -(-V_x // sx)) + 2 * n_s)  # canvas with margins
    for z in range(n_z):
        for y in range(V_y):
            py = (y // sy) * Ny + int(oy[y % sy])
            for x in range(V_x):
                px = (x // sx) * Nx + int(ox[x % sx])
                # kernel tap (j, i) lands on pixel (P_y + j − c_t, P_x + i − c_s), canvas offset n_t, n_s
                image[py + n_t - c_t : py + 2 * n_t - c_t, px + n_s - c_s : px + 2 * n_s - c_s] += volume[z, y, x] * H[z, y % sy, x % sx]
    return image[n_t : n_t + Y, n_s : n_s + X]


def back_project_direct(
    image: torch.Tensor, Ht: torch.Tensor, *, grid: VoxelGrid | None = None, volume_shape: tuple[int, int] | None = None
) -> torch.Tensor:
    """The definition of SPEC §3 as an explicit sum over pixels (slow; a reference for tests).

    ``image`` ``(Y, X)``, ``Ht`` ``(n_z, N_y, N_x, n_t', n_s')`` → volume ``(n_z, V_y, V_x)``: pixel
    ``q`` adds ``f[q] · Ht[q mod N]`` with the kernel centre on its anchor voxel ``R(q)``.
    """
    Y, X = image.shape
    n_z, n_y, n_x, n_t, n_s = Ht.shape
    grid, ((sy, Ny, ry), (sx, Nx, rx)) = _direct_anchors(grid, (n_y, n_x), False)
    V_y, V_x = grid.volume_shape((Y, X)) if volume_shape is None else volume_shape
    c_t, c_s = n_t // 2, n_s // 2
    volume = image.new_zeros(n_z, max(V_y, sy * -(-Y // Ny)) + 2 * n_t, max(V_x, sx * -(-X // Nx)) + 2 * n_s)
    for yy in range(Y):
        qy = (yy // Ny) * sy + int(ry[yy % Ny])
        for xx in range(X):
            qx = (xx // Nx) * sx + int(rx[xx % Nx])
            volume[:, qy + n_t - c_t : qy + 2 * n_t - c_t, qx + n_s - c_s : qx + 2 * n_s - c_s] += image[yy, xx] * Ht[:, yy % Ny, xx % Nx]
    return volume[:, n_t : n_t + V_y, n_s : n_s + V_x]
