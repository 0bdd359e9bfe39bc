"""The polyphase weight: ``H`` (or ``Ht``) gathered into one ``(C_out, C_in)`` matrix per tap.

:func:`polyphase_weight` builds it by a separable torch gather, or by the compiled gather of
:mod:`lfdeconv.transpose.gather` for CPU tensors that need no gradient (same values).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from lfdeconv.core.voxel_grid import VoxelGrid
from lfdeconv.projector.taps import AxisTaps, axis_kernel_index, grid_taps, native_grid


def compiled_gather_applies(K: torch.Tensor) -> bool:
    """The compiled gather serves CPU tensors of numba's dtypes that need no gradient."""
    from lfdeconv.transpose.gather import numba_supports

    return (K.device.type == "cpu" and not K.requires_grad and not K.is_conj() and not K.is_neg()
            and K.dtype in (torch.float32, torch.float64) and numba_supports(np.empty(0, dtype=K.numpy().dtype)))


def _polyphase_weight_compiled(K: torch.Tensor, depth_in_input: bool, taps: tuple[AxisTaps, AxisTaps],
                               order: Sequence[int] | None) -> torch.Tensor:
    """:func:`polyphase_weight` by the compiled table gather (same values, written once, no temporaries)."""
    from lfdeconv.transpose.gather import table_gather_numba

    n_z, c_y, c_x = (int(n) for n in K.shape[:3])
    ty, tx = taps
    T_y, T_x, o_y, o_x = ty.n_taps, tx.n_taps, ty.n, tx.n
    (row_class, row_tap), (col_class, col_tap) = (_identity_tables(t, depth_in_input) for t in taps)
    K_np = K.detach().numpy()
    if depth_in_input:
        w = np.empty((T_y, T_x, o_y, o_x, n_z, c_y, c_x), dtype=K_np.dtype)
    else:  # each tap's matrix stored transposed, (C_in, C_out) = (c_y, c_x, n_z, o_y, o_x)
        w = np.empty((T_y, T_x, c_y, c_x, n_z, o_y, o_x), dtype=K_np.dtype)
    table_gather_numba(K_np, w, row_class, row_tap, col_class, col_tap, _slot_order(order, n_z))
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
    grid = native_grid(K) if grid is None else grid
    expected = grid.voxels if depth_in_input else grid.period
    if (c_y, c_x) != tuple(expected):
        what = "voxel classes (voxels per lenslet)" if depth_in_input else "pixel classes (pixels per lenslet)"
        raise ValueError(f"the kernel has {c_y} × {c_x} classes but the grid has {expected[0]} × {expected[1]} {what}")
    ty, tx = grid_taps(grid, (n_t, n_s), forward=depth_in_input)
    # A separable gather: w[t_y, t_x, u_y, u_x, z, m_y, m_x] = K[z, m_y, m_x, iy[t_y, u_y, m_y], ix[t_x, u_x, m_x]],
    # one input class (m_y, m_x) at a time from the two small index tables (never a full-size index).
    iy = axis_kernel_index(ty).to(K.device).permute(2, 0, 1)  # (t_y, u_y, m_y); index n_t is a zero pad
    ix = axis_kernel_index(tx).to(K.device).permute(2, 0, 1)  # (t_x, u_x, m_x); index n_s is a zero pad
    T_y, T_x, o_y, o_x = ty.n_taps, tx.n_taps, ty.n, tx.n  # taps and output classes
    order = _checked_order(depth_order, n_z)
    if compiled_gather_applies(K):
        return _polyphase_weight_compiled(K, depth_in_input, (ty, tx), order)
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


def _identity_tables(taps: AxisTaps, output_first: bool) -> tuple[np.ndarray, np.ndarray]:
    """One axis of :func:`polyphase_weight`'s source: class ``m`` and kernel index of ``K`` per entry (``-1``: zero).

    Laid out as the weight is stored: ``(t, u, m)`` (``output_first``, the forward weight) or ``(t, m, u)``
    (the back weight, whose tap matrices are stored transposed).
    """
    idx = axis_kernel_index(taps).permute(2, 0, 1).numpy()  # (t, u, m); index k is the zero pad
    valid = idx < taps.k
    cls = np.where(valid, np.arange(idx.shape[2], dtype=np.int64), -1)
    tap = np.where(valid, idx, -1)
    if not output_first:
        cls, tap = cls.transpose(0, 2, 1), tap.transpose(0, 2, 1)
    return np.ascontiguousarray(cls, np.int64), np.ascontiguousarray(tap, np.int64)


def _back_tables(taps, class_t: np.ndarray, kernel_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One axis of the back weight's source in ``H``: ``(t, m, u)`` tables, composed with ``Ht``'s index ``(m, j')``.

    The back weight reads ``Ht[.., m, .., j', ..]`` at ``j' = idx[t, u, m]`` (:func:`axis_kernel_index`), and
    ``Ht`` reads ``H`` at class ``class_t[m, j']`` and kernel index ``kernel_t[m, j']``; both are gathers, so
    their composition is one. Laid out ``(t, m, u)``: the back weight's storage order (pixel classes first).
    """
    idx = axis_kernel_index(taps).permute(2, 1, 0).numpy()  # (t, m, u)
    m = np.arange(idx.shape[1]).reshape(1, -1, 1)
    valid = idx < taps.k
    j = np.where(valid, idx, 0)
    cls, tap = class_t[m, j], kernel_t[m, j]
    valid &= (cls >= 0) & (tap >= 0)
    return (np.ascontiguousarray(np.where(valid, cls, -1), np.int64),
            np.ascontiguousarray(np.where(valid, tap, -1), np.int64))


def _slot_order(depth_order: Sequence[int] | None, n_z: int) -> np.ndarray:
    order = _checked_order(depth_order, n_z)
    return np.arange(n_z, dtype=np.int64) if order is None else np.asarray(order, np.int64)


def polyphase_back_weight(H: torch.Tensor, grid: VoxelGrid | None = None,
                          depth_order: Sequence[int] | None = None) -> torch.Tensor:
    """The back projector's weight, ``polyphase_weight(transpose_psf(H), depth_in_input=False, ...)``, straight from ``H``.

    ``H`` ``(n_z, s_y, s_x, n_t, n_s)`` → ``(T_y, T_x, n_z·s_y·s_x, N_y·N_x)`` with the same values bit for
    bit and the same layout (tap matrices stored transposed). Both the exact transpose and the
    polyphase rearrangement are gathers, so their composition is one gather from ``H`` by two small
    tables per axis: no ``Ht`` is built (peak memory: the weight). Exact transpose mode; the
    compiled path serves CPU float tensors that need no gradient, others go through ``Ht``.
    """
    from lfdeconv.transpose.gather import table_gather_numba
    from lfdeconv.transpose.mapping import transpose_index, transpose_psf

    grid = native_grid(H) if grid is None else grid
    if not compiled_gather_applies(H):
        return polyphase_weight(transpose_psf(H, lenslet_period=grid.period), False, grid, depth_order)
    n_z = int(H.shape[0])
    index = transpose_index(H.shape, lenslet_period=grid.period)
    kernel_t = (index.out_shape.n_t, index.out_shape.n_s)
    ty, tx = grid_taps(grid, kernel_t, forward=False)
    row_class, row_tap = _back_tables(ty, index.class_y, index.kernel_y)
    col_class, col_tap = _back_tables(tx, index.class_x, index.kernel_x)
    (N_y, N_x), (s_y, s_x) = grid.period, grid.voxels
    w = np.empty((ty.n_taps, tx.n_taps, N_y, N_x, n_z, s_y, s_x), dtype=H.detach().numpy().dtype)
    table_gather_numba(H.detach().numpy(), w, row_class, row_tap, col_class, col_tap, _slot_order(depth_order, n_z))
    return torch.from_numpy(w).reshape(ty.n_taps, tx.n_taps, N_y * N_x, n_z * s_y * s_x).transpose(2, 3)


def psf_from_forward_weight(weight: torch.Tensor, kernel: tuple[int, int], grid: VoxelGrid,
                            depth_order: Sequence[int] | None = None) -> torch.Tensor:
    """``H`` ``(n_z, s_y, s_x, n_t, n_s)`` back from its forward weight (the inverse of ``polyphase_weight(H, True, ...)``).

    Every entry of ``H`` sits exactly once in the forward weight (tap ``d`` and pixel class ``u`` with
    ``d·N + u − anchor(m) + c = j``), so ``H`` is a gather of the weight by two small offset tables per
    axis: exact, bit for bit the weight's values (subnormals the projector flushed come back as 0).
    ``depth_order``: the weight's depth slots (:class:`~lfdeconv.projector.plan.DepthPlan`).
    """
    ty, tx = grid_taps(grid, kernel, forward=True)
    (s_y, s_x), (n_t, n_s) = grid.voxels, kernel
    n_z = int(weight.shape[3]) // (s_y * s_x)
    T_x, o_y, o_x = tx.n_taps, ty.n, tx.n
    inner = n_z * s_y * s_x  # strides of the 7-D forward weight (T_y, T_x, o_y, o_x, n_z, s_y, s_x)
    stride_t_y, stride_t_x, stride_u_y, stride_u_x = T_x * o_y * o_x * inner, o_y * o_x * inner, o_x * inner, inner

    def offsets(taps, k: int, n_m: int, stride_t: int, stride_u: int, stride_m: int) -> np.ndarray:  # (m, j)
        idx = axis_kernel_index(taps).permute(2, 0, 1).numpy()  # (t, u, m)
        t, u, m = np.nonzero(idx < k)
        off = np.full((n_m, k), -1, np.int64)
        off[m, idx[t, u, m]] = t * stride_t + u * stride_u + m * stride_m
        if (off < 0).any():  # pragma: no cover - the tap range covers every kernel index by construction
            raise AssertionError("a kernel entry has no place in the forward weight")
        return off

    row = offsets(ty, n_t, s_y, stride_t_y, stride_u_y, s_x)
    col = offsets(tx, n_s, s_x, stride_t_x, stride_u_x, 1)
    order = _slot_order(depth_order, n_z)
    flat = weight.detach().contiguous().reshape(-1)
    H = flat.new_empty((n_z, s_y, s_x, n_t, n_s))
    if compiled_gather_applies(flat):
        from lfdeconv.transpose.gather import offset_gather_numba

        src = flat.numpy()
        for j, z in enumerate(order):  # slot j holds depth z, at offset j · s_y · s_x
            offset_gather_numba(src[j * s_y * s_x:], H[z].numpy(), row, col)
        return H
    row_t, col_t = (torch.as_tensor(a, device=flat.device) for a in (row, col))
    for j, z in enumerate(order):
        for my in range(s_y):  # one class row at a time keeps the index small
            index = row_t[my].view(1, n_t, 1) + col_t.view(s_x, 1, n_s) + j * s_y * s_x
            H[int(z), my] = flat[index]
    return H
