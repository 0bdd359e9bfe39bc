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
from lfdeconv.projector.taps import axis_kernel_index, grid_taps, native_grid


def compiled_gather_applies(K: torch.Tensor) -> bool:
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
