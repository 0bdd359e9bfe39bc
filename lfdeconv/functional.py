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

from typing import NamedTuple

import torch
import torch.nn.functional as F


class AxisTaps(NamedTuple):
    """Polyphase tap range of one axis: period ``n``, kernel size ``k``, taps ``d_min..d_max``."""

    n: int
    k: int
    d_min: int
    d_max: int

    @property
    def n_taps(self) -> int:
        return self.d_max - self.d_min + 1


def axis_taps(period: int, kernel_size: int) -> AxisTaps:
    """Tap range of one axis (SPEC §6)."""
    c = kernel_size // 2
    d_min = -((period - 1 + c) // period)
    d_max = (kernel_size - 1 + period - 1 - c) // period
    return AxisTaps(period, kernel_size, d_min, d_max)


def _axis_kernel_index(taps: AxisTaps) -> torch.Tensor:
    """``idx[u, m, t]``: kernel index for output class ``u``, input class ``m`` and conv2d tap ``t``.

    ``t`` runs in conv2d (cross-correlation) order, ``d = d_max − t``; entries outside the kernel
    point at index ``k`` (a zero pad).
    """
    n, k = taps.n, taps.k
    u = torch.arange(n).view(n, 1, 1)
    m = torch.arange(n).view(1, n, 1)
    d = taps.d_max - torch.arange(taps.n_taps).view(1, 1, -1)
    idx = d * n + u - m + k // 2
    return torch.where((idx >= 0) & (idx < k), idx, torch.full_like(idx, k))


def polyphase_weight(K: torch.Tensor, depth_in_input: bool) -> torch.Tensor:
    """The conv2d weight of the polyphase form of ``K`` (a PSF ``H`` or a transposed PSF ``Ht``).

    Parameters
    ----------
    K : tensor ``(n_z, n_y, n_x, n_t, n_s)``
    depth_in_input : bool
        ``True`` for the forward projector (depths stack into the *input* channels):
        weight ``(T_y, T_x, n_y·n_x, n_z·n_y·n_x)``. ``False`` for the back projector (depths
        stack into the *output* channels): weight ``(T_y, T_x, n_z·n_y·n_x, n_y·n_x)``.
        The layout is tap-major, one ``(C_out, C_in)`` matrix per tap; ``weight.permute(2, 3, 0, 1)``
        is the ordinary ``conv2d`` weight.

    Peak memory: the weight plus one copy of ``K`` (zero-padded by one row and column).
    """
    n_z, n_y, n_x, n_t, n_s = K.shape
    ty, tx = axis_taps(n_y, n_t), axis_taps(n_x, n_s)
    iy = _axis_kernel_index(ty).to(K.device)  # (u_y, m_y, t_y)
    ix = _axis_kernel_index(tx).to(K.device)  # (u_x, m_x, t_x)
    K_pad = F.pad(K, (0, 1, 0, 1))
    # Result axes before reshape: (t_y, t_x, u_y, u_x, z, m_y, m_x), or (t_y, t_x, z, u_y, u_x, m_y, m_x).
    T_y, T_x = ty.n_taps, tx.n_taps
    iy = iy.permute(2, 0, 1)  # (t_y, u_y, m_y)
    ix = ix.permute(2, 0, 1)  # (t_x, u_x, m_x)
    z = torch.arange(n_z, device=K.device)
    my = torch.arange(n_y, device=K.device)
    mx = torch.arange(n_x, device=K.device)
    if depth_in_input:
        zi = z.view(1, 1, 1, 1, n_z, 1, 1)
        ri = iy.reshape(T_y, 1, n_y, 1, 1, n_y, 1)
        ci = ix.reshape(1, T_x, 1, n_x, 1, 1, n_x)
        w = K_pad[zi, my.view(1, 1, 1, 1, 1, n_y, 1), mx.view(1, 1, 1, 1, 1, 1, n_x), ri, ci]
        return w.reshape(T_y, T_x, n_y * n_x, n_z * n_y * n_x)
    zi = z.view(1, 1, n_z, 1, 1, 1, 1)
    ri = iy.reshape(T_y, 1, 1, n_y, 1, n_y, 1)
    ci = ix.reshape(1, T_x, 1, 1, n_x, 1, n_x)
    w = K_pad[zi, my.view(1, 1, 1, 1, 1, n_y, 1), mx.view(1, 1, 1, 1, 1, 1, n_x), ri, ci]
    return w.reshape(T_y, T_x, n_z * n_y * n_x, n_y * n_x)


def polyphase_correlate(x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Multichannel 2-D cross-correlation (``conv2d`` semantics, 'valid') as one matmul per tap.

    ``x`` ``(B, C_in, A_y + T_y − 1, A_x + T_x − 1)`` and tap-major ``weight``
    ``(T_y, T_x, C_out, C_in)`` → ``(B, C_out, A_y, A_x)``. Equal to
    ``F.conv2d(x, weight.permute(2, 3, 0, 1))``. Each column shift is copied once and every row
    shift of it is a zero-copy strided view, so the work is ``T_y · T_x`` large GEMMs; on CPU this
    runs faster than ``conv2d`` for these channel-heavy, small-spatial shapes (see
    ``scripts/bench_projector.py``). Differentiable.
    """
    B, C_in, Hp, Wp = x.shape
    T_y, T_x, C_out, _ = weight.shape
    A_y, A_x = Hp - T_y + 1, Wp - T_x + 1
    out = x.new_zeros((B, C_out, A_y * A_x))
    track = torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad)
    for t_x in range(T_x):
        shifted = x[:, :, :, t_x : t_x + A_x].contiguous()  # (B, C_in, Hp, A_x)
        flat = shifted.view(B, C_in, Hp * A_x)
        for t_y in range(T_y):
            rows = flat[:, :, t_y * A_x : (t_y + A_y) * A_x]  # rows t_y .. t_y + A_y − 1, a view
            w = weight[t_y, t_x]
            if track:
                out = out + torch.matmul(w, rows)
            else:  # accumulate in place, one GEMM per batch item (a stride-0 batched GEMM is slow)
                for b in range(B):
                    out[b].addmm_(w, rows[b])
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


def _polyphase_apply(x: torch.Tensor, weight: torch.Tensor, period: tuple[int, int], kernel: tuple[int, int]) -> torch.Tensor:
    """Shared body of both projections: ``x`` ``(B, C_in, Y, X)`` → ``(B, C_out, Y, X)``."""
    B, _, Y, X = x.shape
    n_y, n_x = period
    ty, tx = axis_taps(n_y, kernel[0]), axis_taps(n_x, kernel[1])
    Ay, Ax = -(-Y // n_y), -(-X // n_x)
    x = F.pad(x, (0, Ax * n_x - X, 0, Ay * n_y - Y))  # zero outside the bounds
    x = space_to_depth(x, period)
    x = F.pad(x, (tx.d_max, -tx.d_min, ty.d_max, -ty.d_min))
    y = polyphase_correlate(x, weight)
    return depth_to_space(y, period)[:, :, :Y, :X]  # nothing is recorded outside the image


def forward_project(volume: torch.Tensor, weight: torch.Tensor, period: tuple[int, int], kernel: tuple[int, int]) -> torch.Tensor:
    """SPEC §2 without background: ``volume`` ``(B, n_z, Y, X)`` → image ``(B, Y, X)``.

    ``weight`` is ``polyphase_weight(H, depth_in_input=True)``; ``kernel`` is ``(n_t, n_s)`` of ``H``.
    """
    return _polyphase_apply(volume, weight, period, kernel)[:, 0]


def back_project(image: torch.Tensor, weight: torch.Tensor, period: tuple[int, int], kernel: tuple[int, int]) -> torch.Tensor:
    """SPEC §3: ``image`` ``(B, Y, X)`` → volume ``(B, n_z, Y, X)``.

    ``weight`` is ``polyphase_weight(Ht, depth_in_input=False)``; ``kernel`` is ``(n_t, n_s)`` of ``Ht``.
    """
    return _polyphase_apply(image[:, None], weight, period, kernel)


class PolyphasePair(NamedTuple):
    """The cached weights of one forward/back projector pair and the sizes they were built for.

    ``weight_forward`` is ``polyphase_weight(H, depth_in_input=True)`` with ``kernel = (n_t, n_s)``
    of ``H``; ``weight_back`` is ``polyphase_weight(Ht, depth_in_input=False)`` with ``kernel_t``
    of the exact ``Ht`` (so that :func:`back_project` with it is the adjoint of
    :func:`forward_project`).
    """

    weight_forward: torch.Tensor
    weight_back: torch.Tensor
    period: tuple[int, int]
    kernel: tuple[int, int]
    kernel_t: tuple[int, int]


class _Project(torch.autograd.Function):
    """``H g`` whose vector–Jacobian product is ``Hᵀ`` by the exact ``Ht`` (and vice versa).

    Both operators are linear, so nothing is saved for the backward pass but the weights, which
    are the projector's own cached tensors (no copy, no shifted inputs).
    """

    @staticmethod
    def forward(volume: torch.Tensor, pair: PolyphasePair) -> torch.Tensor:  # type: ignore[override]
        return forward_project(volume, pair.weight_forward, pair.period, pair.kernel)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:  # type: ignore[override]
        ctx.pair = inputs[1]

    @staticmethod
    def backward(ctx, grad_image: torch.Tensor):  # type: ignore[override]
        return _BackProject.apply(grad_image, ctx.pair), None

    @staticmethod
    def jvp(ctx, tangent_volume: torch.Tensor, _tangent_pair=None) -> torch.Tensor:  # type: ignore[override]
        return _Project.apply(tangent_volume, ctx.pair)  # linear: the JVP is the operator itself


class _BackProject(torch.autograd.Function):
    """``Hᵀ f`` by the exact ``Ht`` whose vector–Jacobian product is ``H``."""

    @staticmethod
    def forward(image: torch.Tensor, pair: PolyphasePair) -> torch.Tensor:  # type: ignore[override]
        return back_project(image, pair.weight_back, pair.period, pair.kernel_t)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:  # type: ignore[override]
        ctx.pair = inputs[1]

    @staticmethod
    def backward(ctx, grad_volume: torch.Tensor):  # type: ignore[override]
        return _Project.apply(grad_volume, ctx.pair), None

    @staticmethod
    def jvp(ctx, tangent_image: torch.Tensor, _tangent_pair=None) -> torch.Tensor:  # type: ignore[override]
        return _BackProject.apply(tangent_image, ctx.pair)


def project_adjoint_pair(volume: torch.Tensor, pair: PolyphasePair) -> torch.Tensor:
    """:func:`forward_project` whose gradient is :func:`back_project` with ``pair.weight_back``.

    ``volume`` ``(B, n_z, Y, X)`` → image ``(B, Y, X)``. The backward pass runs the exact back
    projector (the same kernels as Richardson–Lucy) instead of differentiating the tap loop, and
    keeps no activations. Twice differentiable (each direction's VJP is the other), and forward-mode
    (``torch.func.jvp``) gives the operator itself; ``vmap`` is not supported. The weights
    must not require grad: for gradients with respect to the PSF use :func:`forward_project`.
    """
    return _Project.apply(volume, pair)


def backproject_adjoint_pair(image: torch.Tensor, pair: PolyphasePair) -> torch.Tensor:
    """:func:`back_project` whose gradient is :func:`forward_project`: image ``(B, Y, X)`` → volume ``(B, n_z, Y, X)``."""
    return _BackProject.apply(image, pair)


def forward_project_direct(volume: torch.Tensor, H: torch.Tensor) -> torch.Tensor:
    """The definition of SPEC §2 as an explicit sum over voxels (slow; a reference for tests).

    ``volume`` ``(n_z, Y, X)``, ``H`` ``(n_z, n_y, n_x, n_t, n_s)`` → image ``(Y, X)``.
    """
    n_z, Y, X = volume.shape
    _, n_y, n_x, n_t, n_s = H.shape
    c_t, c_s = n_t // 2, n_s // 2
    image = volume.new_zeros(Y + n_t, X + n_s)  # working canvas with margins
    for z in range(n_z):
        for y in range(Y):
            for x in range(X):
                # kernel tap (j, i) lands on pixel (y + j − c_t, x + i − c_s)
                image[y : y + n_t, x : x + n_s] += volume[z, y, x] * H[z, y % n_y, x % n_x]
    return image[c_t : c_t + Y, c_s : c_s + X]


def back_project_direct(image: torch.Tensor, Ht: torch.Tensor) -> torch.Tensor:
    """The definition of SPEC §3 as an explicit sum over pixels (slow; a reference for tests).

    ``image`` ``(Y, X)``, ``Ht`` ``(n_z, n_y, n_x, n_t, n_s)`` → volume ``(n_z, Y, X)``.
    """
    Y, X = image.shape
    n_z, n_y, n_x, n_t, n_s = Ht.shape
    c_t, c_s = n_t // 2, n_s // 2
    volume = image.new_zeros(n_z, Y + n_t, X + n_s)
    for yy in range(Y):
        for xx in range(X):
            volume[:, yy : yy + n_t, xx : xx + n_s] += image[yy, xx] * Ht[:, yy % n_y, xx % n_x]
    return volume[:, c_t : c_t + Y, c_s : c_s + X]
