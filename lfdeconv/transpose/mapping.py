"""The index mapping between ``H`` and ``Ht`` and the transpose built from it (docs/theory.md#the-index-mapping-h-ht).

The exact mapping (0-based, odd kernel sizes, ``c_t = n_t // 2``, ``c_s = n_s // 2``)::

    Ht[z, n', m', j', i'] = H[z, (n' + j' - c_t) mod n_y, (m' + i' - c_s) mod n_x,
                              n_t - 1 - j', n_s - 1 - i']

It is separable: the row pair ``(n', j')`` alone decides the source row pair ``(N, J)`` and the
column pair ``(m', i')`` alone decides ``(M, I)``. The gather index is therefore two small
tables, ``(n_y, n_t)`` and ``(n_x, n_s)``, never a full-size tensor. The mapping is a bijection
and an involution: transposing ``Ht`` gives back ``H`` bit for bit. It is exact for every shape
(any ``n_x``, ``n_y``, odd or even; ``n_s < n_x``; non-square) — it is what makes the back
projection of docs/theory.md#back-projection-with-ht the exact adjoint of the forward projection of docs/theory.md#the-forward-model.

On a coarser voxel grid (``s`` voxels per ``N``-pixel lenslet, ``transpose_psf(H,
lenslet_period=(N_y, N_x))``) the same derivation gives, per axis, for pixel class ``u`` and
back-projection tap ``j'``::

    w = r(u) + j' − c',   Ht[.., u, .., j', ..] = H[.., w mod s, .., u − (⌊w/s⌋·N + o(w mod s)) + c, ..]

with the anchors ``o`` (voxel → pixel) and ``r`` (pixel → voxel) of :mod:`lfdeconv.core.voxel_grid`.
It is still separable and still a pure gather; ``Ht`` has ``N`` pixel classes per axis and odd
kernels measured in voxels. For ``s = N`` it is the formula above.

Even kernel sizes are padded by one zero row/column at the high end first
(:func:`lfdeconv.core.psf.pad_kernel_to_odd`), so ``transpose_psf`` returns shape
``(n_z, n_y, n_x, n_t | 1, n_s | 1)``. The padding is virtual: the tables point at it with ``-1``
and nothing is copied.

``transpose_mode="prevedel"`` reproduces, bit for bit, the unpadded literal loops of the paper's
eqs. (4)–(9) — the ``Ht`` of Prevedel et al.'s ``calcHt.m``. That array has a zero border and is
**not** the exact adjoint; :func:`prevedel_dropped_mass` says how much of ``H``'s mass it loses.
"""
from __future__ import annotations

import warnings
from typing import Iterator, Literal, NamedTuple

import numpy as np
import torch

from lfdeconv.transpose import gather as _gather
from lfdeconv.core.psf import ArrayLike, PSFShape, psf_shape
from lfdeconv.core.voxel_grid import GridAxis, VoxelGrid, voxel_grid

TransposeMode = Literal["exact", "prevedel"]
_MODES = ("exact", "prevedel")


class CompatibilityWarning(UserWarning):
    """Emitted by ``transpose_mode="prevedel"``: the result is not the exact adjoint; it says how much mass is lost.

    ``dropped_fraction`` holds that fraction of ``sum(H)`` as a number.
    """

    def __init__(self, message: str, dropped_fraction: float = float("nan")) -> None:
        super().__init__(message)
        self.dropped_fraction = dropped_fraction


class TransposeIndex(NamedTuple):
    """The separable gather index of ``Ht`` from ``H``.

    ``Ht[z, n', m', j', i'] = H[z, class_y[n', j'], class_x[m', i'], kernel_y[n', j'], kernel_x[m', i']]``
    and zero wherever any of the four entries is ``-1``.

    Attributes
    ----------
    class_y, kernel_y : ndarray of int64, shape ``(n_y, n_t_out)``
        Source class row ``N`` and kernel row ``J`` for each output row pair ``(n', j')``.
    class_x, kernel_x : ndarray of int64, shape ``(n_x, n_s_out)``
        Source class column ``M`` and kernel column ``I`` for each output column pair ``(m', i')``.
    in_shape, out_shape : PSFShape
        Shapes of ``H`` and ``Ht`` (``out_shape`` has odd kernel sizes in exact mode, and
        ``N_y × N_x`` pixel classes on a coarser voxel grid).
    mode : str
        The transpose mode that built the index, ``"exact"`` or ``"prevedel"``.
    grid : VoxelGrid
        The lateral grid (voxels and pixels per lenslet).
    """

    class_y: np.ndarray
    kernel_y: np.ndarray
    class_x: np.ndarray
    kernel_x: np.ndarray
    in_shape: PSFShape
    out_shape: PSFShape
    mode: str
    grid: VoxelGrid | None = None

    def offsets(self) -> tuple[np.ndarray, np.ndarray]:
        """Flat source offsets within one C-contiguous depth of ``H``: ``(row_off, col_off)``.

        ``row_off[n', j'] = N · (n_x n_t n_s) + J · n_s`` and ``col_off[m', i'] = M · (n_t n_s) + I``,
        so the source of ``Ht[z, n', m', j', i']`` is ``H[z].ravel()[row_off + col_off]``; ``-1``
        marks zeros.
        """
        s = self.in_shape
        row = np.where(
            (self.class_y >= 0) & (self.kernel_y >= 0),
            self.class_y * (s.n_x * s.n_t * s.n_s) + self.kernel_y * s.n_s,
            -1,
        )
        col = np.where(
            (self.class_x >= 0) & (self.kernel_x >= 0),
            self.class_x * (s.n_t * s.n_s) + self.kernel_x,
            -1,
        )
        return np.ascontiguousarray(row, np.int64), np.ascontiguousarray(col, np.int64)

    def source_mask(self) -> tuple[np.ndarray, np.ndarray]:
        """Which source row pairs ``(N, J)`` ``(n_y, n_t)`` and column pairs ``(M, I)`` ``(n_x, n_s)`` are read."""
        s = self.in_shape
        rows = np.zeros((s.n_y, s.n_t), bool)
        ok = (self.class_y >= 0) & (self.kernel_y >= 0)
        rows[self.class_y[ok], self.kernel_y[ok]] = True
        cols = np.zeros((s.n_x, s.n_s), bool)
        ok = (self.class_x >= 0) & (self.kernel_x >= 0)
        cols[self.class_x[ok], self.kernel_x[ok]] = True
        return rows, cols


def _exact_axis(axis: GridAxis, n_kernel: int) -> tuple[np.ndarray, np.ndarray]:
    """One axis of the exact mapping: tables ``(N, k')`` of source class and source tap, ``-1`` for zeros.

    Pixel class ``u`` and back-projection tap ``j'`` (voxel offset ``δ = j' − c'`` from the pixel's
    anchor voxel ``r(u)``) read the voxel ``w = r(u) + δ`` counted from the pixel's lenslet: class
    ``w mod s`` and kernel tap ``u − P(w) + c``, with ``P(w) = ⌊w/s⌋·N + o(w mod s)`` its anchor pixel
    and ``c = k // 2`` (see :mod:`lfdeconv.core.voxel_grid`). ``c'`` is the largest ``|δ|`` any tap of
    ``H`` reaches, so ``k' = 2c' + 1`` is odd and centred. For ``s = N`` this is docs/theory.md#the-index-mapping-h-ht:
    class ``(u + j' − c) mod N``, tap ``k|1 − 1 − j'``, with the virtual high-end pad of an even
    kernel marked ``-1``.
    """
    N, s, k = axis.period, axis.voxels, n_kernel
    c = k // 2
    o, r = axis.voxel_anchors(), axis.pixel_anchors()
    w = np.arange(s * (-(k // N) - 2), s * ((N + c) // N + 2), dtype=np.int64)  # covers every voxel that reaches
    anchor = (w // s) * N + o[w % s]  # P(w), strictly increasing
    tap = np.arange(N, dtype=np.int64)[:, None] - anchor[None, :] + c  # (u, w)
    valid = (tap >= 0) & (tap < k)
    delta = w[None, :] - r[:, None]
    c_out = int(np.abs(delta[valid]).max())
    src_class = np.full((N, 2 * c_out + 1), -1, np.int64)
    src_tap = np.full((N, 2 * c_out + 1), -1, np.int64)
    uu, ww = np.nonzero(valid)
    jj = delta[uu, ww] + c_out
    src_class[uu, jj] = w[ww] % s
    src_tap[uu, jj] = tap[uu, ww]
    return src_class, src_tap


def _prevedel_axis(n_class: int, n_kernel: int) -> tuple[np.ndarray, np.ndarray]:
    """One axis of the paper's literal loops, eqs. (4)–(9), 1-based as printed, without padding.

    For columns: ``n_class = n_x``, ``n_kernel = n_s``, loop variable ``m`` over the extended
    classes and ``i`` over kernel columns; rows are the same with ``n_y``, ``n_t``, ``n``, ``j``.
    """
    src_class = np.full((n_class, n_kernel), -1, np.int64)
    src_tap = np.full((n_class, n_kernel), -1, np.int64)
    shift = (n_kernel - n_class) // 2  # ⌊(n_s − n_x)/2⌋, a floor also when negative
    for m in range(1, n_kernel + 1):  # m = 1 .. n_x + (n_s − n_x)
        alpha = m - shift  # eq. (4)
        M = (alpha - 1) % n_class + 1  # eq. (5), with the ceiling its second case needs
        for i in range(1, n_kernel + 1):
            i_out = n_kernel - i + (n_kernel % 2)  # eq. (8)
            m_out = i - n_class + alpha + (n_class - 1) // 2 - shift  # eq. (6)
            if i_out > 0 and 0 < m_out <= n_class:
                src_class[m_out - 1, i_out - 1] = M - 1
                src_tap[m_out - 1, i_out - 1] = i - 1
    return src_class, src_tap


def transpose_index(
    shape: tuple[int, ...] | torch.Size,
    transpose_mode: TransposeMode = "exact",
    *,
    lenslet_period: tuple[int, int] | None = None,
    mode: TransposeMode | None = None,
) -> TransposeIndex:
    """The gather index that builds ``Ht`` from a PSF of ``shape`` (two small tables, see :class:`TransposeIndex`).

    ``lenslet_period`` ``(N_y, N_x)`` is the sensor's pixels per lenslet when ``H`` has a coarser
    voxel grid (its class axes are then ``(s_y, s_x)`` voxels per lenslet, ``s ≤ N``); ``None``
    means ``N = s``, the one-grid model. ``Ht`` then has ``N_y × N_x`` pixel classes and kernels
    measured in voxels (:mod:`lfdeconv.core.voxel_grid`). ``mode=`` is the deprecated name of
    ``transpose_mode``.
    """
    mode = resolve_transpose_mode(transpose_mode, mode, "transpose_index")
    s = psf_shape(shape)
    grid = voxel_grid(lenslet_period if lenslet_period is not None else (s.n_y, s.n_x), (s.n_y, s.n_x))
    if mode == "exact":
        cy, ky = _exact_axis(grid.y, s.n_t)
        cx, kx = _exact_axis(grid.x, s.n_s)
        out = PSFShape(s.n_z, grid.y.period, grid.x.period, cy.shape[1], cx.shape[1])
    elif mode == "prevedel":
        if not grid.native:
            raise ValueError(
                f"transpose_mode='prevedel' reproduces calcHt.m, which knows only one voxel per pixel; this PSF has "
                f"{s.n_y} × {s.n_x} voxels per {grid.y.period} × {grid.x.period}-pixel lenslet: use transpose_mode='exact'"
            )
        out = s
        cy, ky = _prevedel_axis(s.n_y, s.n_t)
        cx, kx = _prevedel_axis(s.n_x, s.n_s)
    else:
        raise ValueError(f"transpose_mode must be one of {_MODES}, got {mode!r}")
    return TransposeIndex(cy, ky, cx, kx, s, out, mode, grid)


def prevedel_dropped_mass(H: ArrayLike) -> float:
    """Fraction of ``sum(H)`` that the compatibility mode (``transpose_mode="prevedel"``) leaves out of ``Ht``.

    The exact mode is a bijection and drops nothing.
    """
    index = transpose_index(H.shape, "prevedel")
    rows, cols = index.source_mask()
    t = torch.as_tensor(H).detach()
    total = float(t.sum(dtype=torch.float64))
    if total == 0.0:
        return 0.0
    r = torch.as_tensor(rows, dtype=torch.float64, device=t.device)
    c = torch.as_tensor(cols, dtype=torch.float64, device=t.device)
    kept = sum(float(torch.einsum("ymts,yt,ms->", t[z].to(torch.float64), r, c)) for z in range(t.shape[0]))
    return max(0.0, 1.0 - kept / total)


def _numba_depth(src: np.ndarray, out_z: np.ndarray | None, offsets, depth_shape) -> np.ndarray:
    """The compiled gather of one depth into ``out_z`` (or a new array); a non-contiguous ``out_z`` gets a copy."""
    target = out_z if out_z is not None and out_z.flags.c_contiguous else np.empty(depth_shape, src.dtype)
    _gather.gather_depth_numba(src, target, *offsets)
    if out_z is not None and target is not out_z:
        out_z[...] = target
        return out_z
    return target


def _transpose_depth(src: ArrayLike, index: TransposeIndex, offsets, out_z: ArrayLike | None) -> ArrayLike:
    """``Ht[z]`` from ``H[z]`` (4-D), writing into ``out_z`` when given."""
    o = index.out_shape
    depth_shape = (o.n_y, o.n_x, o.n_t, o.n_s)
    if isinstance(src, np.ndarray) and _gather.numba_supports(src):
        return _numba_depth(src, out_z, offsets, depth_shape)
    if isinstance(src, torch.Tensor) and src.device.type == "cpu" and not src.requires_grad:
        try:
            # a conjugate or negative view has no numpy form; resolving copies this depth only
            src_np = src.resolve_conj().resolve_neg().numpy()
        except TypeError:  # dtypes numpy lacks (bfloat16)
            src_np = None
        if src_np is not None and _gather.numba_supports(src_np):
            if out_z is None:
                return torch.from_numpy(_numba_depth(src_np, None, offsets, depth_shape))
            _numba_depth(src_np, out_z.detach().numpy(), offsets, depth_shape)
            return out_z
    tables = [torch.as_tensor(t) for t in (index.class_y, index.kernel_y, index.class_x, index.kernel_x)]
    result = _gather.gather_depth_torch(torch.as_tensor(src), *tables)
    if isinstance(src, np.ndarray):
        result = result.numpy()
    if out_z is None:
        return result
    if isinstance(out_z, np.ndarray):
        out_z[...] = result
    else:
        out_z.copy_(result)
    return out_z


def resolve_transpose_mode(transpose_mode: TransposeMode, mode: TransposeMode | None, caller: str) -> TransposeMode:
    """``transpose_mode``, or the deprecated keyword ``mode`` where it is given (with a :class:`DeprecationWarning`)."""
    if mode is None:
        return transpose_mode
    warnings.warn(f"{caller}(mode=...) is deprecated; use transpose_mode=...", DeprecationWarning, stacklevel=3)
    return mode


def _check_mode(mode: str, H: ArrayLike) -> None:
    if mode not in _MODES:
        raise ValueError(f"transpose_mode must be one of {_MODES}, got {mode!r}")
    if mode == "prevedel":
        dropped = prevedel_dropped_mass(H)
        message = (
            f"transpose_mode='prevedel' reproduces calcHt.m's unpadded loops; it is not the exact adjoint and "
            f"drops {100 * dropped:.3g}% of the PSF's mass. Use transpose_mode='exact' (the default) for the "
            "true transpose."
        )
        warnings.warn(CompatibilityWarning(message, dropped), stacklevel=3)


def transpose_psf_by_depth(
    H: ArrayLike, transpose_mode: TransposeMode = "exact", *, lenslet_period: tuple[int, int] | None = None,
    mode: TransposeMode | None = None,
) -> Iterator[tuple[int, ArrayLike]]:
    """Yield ``(z, Ht[z])`` one depth at a time, reading only ``H[z]`` for each.

    With a memory-mapped ``H`` (``np.load(..., mmap_mode="r")``, ``tifffile.memmap``) this streams
    a PSF larger than memory: peak memory is one input and one output depth. Each ``Ht[z]`` has
    shape ``(n_y, n_x, n_t | 1, n_s | 1)`` in exact mode (``(N_y, N_x, n_t', n_s')`` with
    ``lenslet_period``, as in :func:`transpose_psf`). ``mode=`` is the deprecated name of ``transpose_mode``.
    """
    mode = resolve_transpose_mode(transpose_mode, mode, "transpose_psf_by_depth")
    index = transpose_index(H.shape, mode, lenslet_period=lenslet_period)  # errors now, not at the first next()
    _check_mode(mode, H)
    offsets = index.offsets()
    return ((z, _transpose_depth(H[z], index, offsets, None)) for z in range(index.in_shape.n_z))


def _overlaps(a: "np.ndarray | torch.Tensor", b: "np.ndarray | torch.Tensor") -> bool:
    """Whether two arrays, or two tensors on one device, may share memory (their storages overlap)."""
    if isinstance(a, torch.Tensor):
        if a.device != b.device or a.device.type == "meta":
            return False
        def extent(t: torch.Tensor) -> tuple[int, int]:  # first and one-past-last byte a view can touch
            span = sum((n - 1) * abs(st) for n, st in zip(t.shape, t.stride())) if t.numel() else -1
            return t.data_ptr(), t.data_ptr() + (span + 1) * t.element_size()

        (a0, a1), (b0, b1) = extent(a), extent(b)
        return a0 < b1 and b0 < a1
    return bool(np.may_share_memory(a, b))


def transpose_psf(
    H: ArrayLike,
    transpose_mode: TransposeMode = "exact",
    out: ArrayLike | None = None,
    *,
    lenslet_period: tuple[int, int] | None = None,
    mode: TransposeMode | None = None,
) -> ArrayLike:
    """The transposed PSF ``Ht`` of docs/theory.md#back-projection-with-ht to #the-index-mapping-h-ht, built by the separable gather index.

    Parameters
    ----------
    H : torch.Tensor or numpy.ndarray, shape ``(n_z, n_y, n_x, n_t, n_s)``
        The PSF in lfdeconv's layout (see :mod:`lfdeconv.core.psf`). Any dtype and device.
    transpose_mode : {"exact", "prevedel"}
        ``"exact"`` (default): the true adjoint mapping; even kernel sizes are padded at the high
        end, so the result has shape ``(n_z, n_y, n_x, n_t | 1, n_s | 1)``. ``"prevedel"``: the
        paper's unpadded literal loops, bit for bit the ``Ht`` of Prevedel et al.'s ``calcHt.m``
        (same shape as ``H``; not the exact adjoint; a :class:`CompatibilityWarning` gives the
        fraction of mass it drops).
    out : same kind as ``H``, optional
        Preallocated result (for example a ``np.memmap`` on disk), written depth by depth. It must
        have ``H``'s dtype (and, for tensors, device): the transpose never converts values.
    lenslet_period : (N_y, N_x), optional
        Pixels per lenslet when ``H`` is on a coarser voxel grid: ``H`` is then
        ``(n_z, s_y, s_x, n_t, n_s)`` with ``s ≤ N`` voxels per lenslet and ``Ht`` is
        ``(n_z, N_y, N_x, n_t', n_s')``: one back-projection kernel per pixel class, in voxels,
        odd and centred on the pixel's anchor voxel (:mod:`lfdeconv.core.voxel_grid`). ``None`` (or
        ``N = s``) is the one-grid model, bit for bit.
    mode : deprecated name of ``transpose_mode`` (a :class:`DeprecationWarning`).

    Returns
    -------
    Ht : same kind, dtype and device as ``H``.

    Notes
    -----
    The transpose is a pure rearrangement: every value of ``Ht`` is a value of ``H`` (or an exact
    zero), so it is exact in every dtype. Transposing twice gives ``H`` back bit for bit for odd
    kernel sizes. CPU tensors and arrays use a compiled parallel loop (:mod:`lfdeconv.transpose.gather`:
    one source slab per output row pair, the next slab prefetched) that takes about 2–3 × a torch
    copy into memory written before; into fresh memory both pay the same page faults. Other
    devices, dtypes numba lacks, and tensors that require grad use torch ops (differentiable).
    """
    if not isinstance(H, (torch.Tensor, np.ndarray)):
        raise TypeError(f"H must be a torch.Tensor or numpy.ndarray, got {type(H).__name__}")
    mode = resolve_transpose_mode(transpose_mode, mode, "transpose_psf")
    index = transpose_index(H.shape, mode, lenslet_period=lenslet_period)
    _check_mode(mode, H)
    o = index.out_shape
    if out is None:
        if isinstance(H, torch.Tensor):
            if H.requires_grad or H.device.type != "cpu":
                offsets = None
                depths = [_transpose_depth(H[z], index, offsets, None) for z in range(o.n_z)]
                return torch.stack(depths, 0)
            # plain 4 KiB pages: huge pages (madvise) made later transposes 1.5x faster but the first one
            # in a process 2x slower on this project's VMs, and a run transposes once
            out = torch.empty(tuple(o), dtype=H.dtype, device=H.device)
        else:
            out = np.empty(tuple(o), dtype=H.dtype)
    else:
        if tuple(out.shape) != tuple(o):
            raise ValueError(f"out has shape {tuple(out.shape)}; transpose_psf(transpose_mode={mode!r}) needs {tuple(o)}")
        same_kind = isinstance(out, torch.Tensor) if isinstance(H, torch.Tensor) else isinstance(out, np.ndarray)
        if not same_kind:
            raise TypeError(f"out must be the same kind as H ({type(H).__name__}), got {type(out).__name__}")
        if out.dtype != H.dtype:
            raise TypeError(
                f"out has dtype {out.dtype} but H is {H.dtype}; the transpose copies values and never converts "
                f"them: allocate out with H's dtype, or convert H first"
            )
        if isinstance(out, torch.Tensor):
            if out.device != H.device:
                raise ValueError(f"out is on {out.device} but H is on {H.device}; allocate out on {H.device}")
            if out.is_conj() or out.is_neg():
                raise ValueError("out is a conjugate or negative view; pass a plain tensor (e.g. torch.empty_like)")
        if _overlaps(H, out):
            raise ValueError("out shares memory with H; the gather reads H while it writes out, so it cannot "
                             "work in place: allocate a separate out")
    offsets = index.offsets()
    for z in range(o.n_z):
        _transpose_depth(H[z], index, offsets, out[z])
    return out
