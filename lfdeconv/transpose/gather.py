"""Pure kernels for the separable PSF gather ``out[n, m, j, i] = src[row[n, j] + col[m, i]]``.

``src`` is one depth of a PSF, ``(n_y, n_x, n_t, n_s)``, read through its flat index; ``row`` and
``col`` are the two small offset tables of :func:`lfdeconv.transpose.mapping.transpose_index` (``-1`` marks
an output entry that receives zero). No full-size index is ever built.

Two implementations with identical results:

* :func:`gather_depth_numba` — a compiled loop with ``(n, j)`` outermost, so that for one output
  row pair the source slab ``src[N, :, J, :]`` (``n_x · n_s`` values) stays in cache while its
  output rows are written contiguously (docs/theory.md#why-a-gather-and-how-fast). Parallel over ``(n, j)``. CPU, numpy arrays.
  While it gathers one slab it prefetches the next one (into L2): the slab is ``n_x`` short rows
  in different pages, read along diagonals, which no hardware prefetcher follows, so without the
  hint every new cache line is a demand miss.
* :func:`gather_depth_torch` — the same gather in torch ops, for any device, any dtype, and for
  autograd (used when the PSF requires grad).
"""
from __future__ import annotations

import numpy as np
import torch

try:  # numba is a declared dependency; the torch path keeps everything working without it.
    import numba
    from numba.core import cgutils, types as nb_types
    from numba.extending import intrinsic

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only in broken installs
    numba = None
    HAVE_NUMBA = False

NUMBA_DTYPES = (np.float32, np.float64, np.int32, np.int64, np.uint16, np.uint8, np.int16)


if HAVE_NUMBA:

    @intrinsic
    def _prefetch_l2(typingctx, arr, idx):  # pragma: no cover - compiled
        """``llvm.prefetch`` of ``arr[idx]`` for reading, into L2 (x86 ``prefetcht1``); a hint only, never faults."""
        if not isinstance(arr, nb_types.Array) or not isinstance(idx, nb_types.Integer):
            return None

        def codegen(context, builder, signature, args):
            from llvmlite import ir

            a = context.make_array(signature.args[0])(context, builder, args[0])
            i = context.cast(builder, args[1], signature.args[1], nb_types.intp)
            i8p = ir.IntType(8).as_pointer()
            ptr = builder.bitcast(builder.gep(a.data, [i]), i8p)
            i32 = ir.IntType(32)
            opaque = getattr(i8p, "is_opaque", False)
            fnty = ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32])
            fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.prefetch.p0" if opaque else "llvm.prefetch.p0i8")
            # (address, rw = read, locality = 2 -> L2, cache type = data)
            builder.call(fn, [ptr, ir.Constant(i32, 0), ir.Constant(i32, 2), ir.Constant(i32, 1)])
            return context.get_dummy_value()

        return nb_types.void(arr, idx), codegen

    @numba.njit(parallel=True, cache=True, boundscheck=False, nogil=True)
    def _gather_depth_kernel(src_flat, out, row_off, col_off, n_x_in, n_s_in, row_stride, prefetch):  # pragma: no cover - compiled
        # out[n, m, j, i] = src_flat[row_off[n, j] + col_off[m, i]] (0 where either is -1). For each output
        # row pair (n, j) the source slab rows row_off[n, j] + M * row_stride + [0, n_s_in) are read; with
        # prefetch, while slab q is gathered slab q + 1 is prefetched, n_x_in / n_x of its rows per row m.
        n_y, n_x, n_t, n_s = out.shape
        o = out.reshape(-1)
        line = max(1, 64 // src_flat.itemsize)
        total = n_y * n_t
        per_m = (n_x_in + n_x - 1) // n_x
        for q in numba.prange(total):
            n = q // n_t
            j = q - n * n_t
            r = row_off[n, j]
            r_next = -1
            if prefetch and q + 1 < total:
                n_next = (q + 1) // n_t
                r_next = row_off[n_next, q + 1 - n_next * n_t]
            for m in range(n_x):
                if r_next >= 0:
                    for M in range(m * per_m, min(n_x_in, (m + 1) * per_m)):
                        s0 = r_next + M * row_stride
                        for k in range(0, n_s_in, line):
                            _prefetch_l2(src_flat, s0 + k)
                        _prefetch_l2(src_flat, s0 + n_s_in - 1)
                base = ((n * n_x + m) * n_t + j) * n_s
                if r < 0:
                    for i in range(n_s):
                        o[base + i] = 0
                else:
                    for i in range(n_s):
                        c = col_off[m, i]
                        # unsigned index: no negative-index wraparound test, so the loop vectorizes to a gather
                        v = src_flat[np.uint64(r + max(c, 0))]
                        o[np.uint64(base + i)] = v if c >= 0 else 0


def numba_supports(array: np.ndarray) -> bool:
    """Whether the compiled kernel handles this array's dtype."""
    return HAVE_NUMBA and array.dtype.type in NUMBA_DTYPES


PREFETCH_MAX_ROWS = 64


def gather_depth_numba(
    src: np.ndarray, out: np.ndarray, row_off: np.ndarray, col_off: np.ndarray, *, prefetch: bool | None = None
) -> np.ndarray:
    """Compiled gather of one depth. ``src`` is made C-contiguous if it is not; ``out`` must be C-contiguous.

    Shapes: ``src`` any 4-D ``(n_y, n_x, n_t, n_s)`` PSF depth (flat index used), ``out``
    ``(n_y', n_x', n_t', n_s')``, ``row_off`` ``(n_y', n_t')`` and ``col_off`` ``(n_x', n_s')`` int64.

    ``prefetch`` (default: when the source slab has at most ``PREFETCH_MAX_ROWS`` = 64 rows,
    ``n_x ≤ 64``) prefetches the next slab while one is gathered. Measured on R29 (one thread,
    4 KiB pages): 20 % faster with 55 rows per slab, 10–20 % slower with 95, where each slab's rows
    already span more pages than the first-level TLB holds. The result is the same either way.
    """
    src_c = np.ascontiguousarray(src)
    src_flat = src_c.reshape(-1)
    if src_flat.size == 0:
        raise ValueError("empty PSF depth")
    if src_c.ndim != 4:
        raise ValueError(f"src must be one 4-D PSF depth (n_y, n_x, n_t, n_s), got shape {src_c.shape}")
    _, n_x_in, n_t_in, n_s_in = src_c.shape
    # numba's OpenMP layer shares the OpenMP runtime with torch and would leave torch's thread
    # count at numba's (all cores): use torch's count, and put it back afterwards.
    threads = torch.get_num_threads()
    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
    try:
        if prefetch is None:
            prefetch = n_x_in <= PREFETCH_MAX_ROWS
        _gather_depth_kernel(src_flat, out, row_off, col_off, n_x_in, n_s_in, n_t_in * n_s_in, bool(prefetch))
    finally:
        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
    return out


def gather_depth_torch(
    src: torch.Tensor,
    class_y: torch.Tensor,
    kernel_y: torch.Tensor,
    class_x: torch.Tensor,
    kernel_x: torch.Tensor,
) -> torch.Tensor:
    """The same gather with torch ops, one output class row at a time (differentiable).

    ``src`` is one depth ``(n_y, n_x, n_t, n_s)``; the tables are those of
    :class:`lfdeconv.transpose.mapping.TransposeIndex` (``-1`` = zero). Index tensors stay small
    (``n_t'`` and ``n_x' · n_s'`` entries); peak extra memory is two buffers of one output class
    row, ``n_t' · n_x' · n_s'`` elements.
    """
    n_x, n_s = src.shape[1], src.shape[3]
    dev = src.device
    col_valid = (class_x >= 0) & (kernel_x >= 0)
    col_flat = (class_x.clamp(min=0) * n_s + kernel_x.clamp(min=0)).reshape(-1).to(dev)
    col_mask = None if bool(col_valid.all()) else col_valid.reshape(-1).to(dev, src.dtype)
    n_xo, n_so = class_x.shape
    rows = []
    for n in range(class_y.shape[0]):
        r_valid = (class_y[n] >= 0) & (kernel_y[n] >= 0)
        sel = src[class_y[n].clamp(min=0).to(dev), :, kernel_y[n].clamp(min=0).to(dev), :]  # (n_t', n_x, n_s)
        vals = sel.reshape(sel.shape[0], n_x * n_s).index_select(1, col_flat)
        if col_mask is not None:
            vals = vals * col_mask
        if not bool(r_valid.all()):
            vals = vals * r_valid.to(dev, src.dtype)[:, None]
        rows.append(vals.reshape(-1, n_xo, n_so).permute(1, 0, 2))
    return torch.stack(rows, 0)


if HAVE_NUMBA:

    @numba.njit(parallel=True, cache=True, boundscheck=False, nogil=True)
    def _polyphase_kernel(K, out, iy, ix):  # pragma: no cover - compiled
        # out[ty, tx, uy, ux, z, my, mx] = K[z, my, mx, iy[ty, uy, my], ix[tx, ux, mx]] (-1: zero)
        T_y, T_x, o_y, o_x, n_z, c_y, c_x = out.shape
        for q in numba.prange(T_y * o_y):
            ty = q // o_y
            uy = q - ty * o_y
            for z in range(n_z):
                for my in range(c_y):
                    r = iy[ty, uy, my]
                    for tx in range(T_x):
                        for ux in range(o_x):
                            if r < 0:
                                for mx in range(c_x):
                                    out[ty, tx, uy, ux, z, my, mx] = 0
                                continue
                            for mx in range(c_x):
                                c = ix[tx, ux, mx]
                                if c < 0:
                                    out[ty, tx, uy, ux, z, my, mx] = 0
                                else:
                                    out[ty, tx, uy, ux, z, my, mx] = K[z, my, mx, r, c]


def polyphase_gather_numba(K: np.ndarray, out: np.ndarray, iy: np.ndarray, ix: np.ndarray) -> np.ndarray:
    """Compiled polyphase gather ``out[ty, tx, uy, ux, z, my, mx] = K[z, my, mx, iy[ty, uy, my], ix[tx, ux, mx]]``.

    ``K`` ``(n_z, c_y, c_x, n_t, n_s)``; ``out`` a 7-D array (any strides: the back weight's
    layout is passed as a transposed view); ``iy`` ``(T_y, o_y, c_y)`` and ``ix`` ``(T_x, o_x, c_x)``
    int64 kernel indices, ``-1`` for a zero. Parallel over ``(ty, uy)``; for each ``(z, my)`` the
    source rows ``K[z, my, :, r, :]`` stay in cache while every column tap reads them.
    """
    threads = torch.get_num_threads()
    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
    try:
        _polyphase_kernel(np.ascontiguousarray(K), out, iy, ix)
    finally:
        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
    return out
