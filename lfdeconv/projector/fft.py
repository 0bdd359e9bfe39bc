"""The projection by real FFTs: ``f = Σ_z Σ_class (g_{z,class} on the lenslet lattice) ⊛ H[z, class]`` and its exact adjoint.

Per axis a voxel ``v = a·s + m`` sits at pixel ``a·N + o(m)`` (:mod:`lfdeconv.core.voxel_grid`). On a
circular grid of ``L = N·M`` pixels the volume class ``(z, m)`` is its block grid ``g_{z,m}[a]``
put on every ``N``-th pixel, so its spectrum is the ``M``-point DFT ``G_{z,m}`` tiled ``N`` times;
the anchor shift ``o(m)`` is folded into the PSF spectrum ``S_{z,m} = DFT_L(h_{z,m})``, where
``h_{z,m}`` is the kernel placed with its centre at ``o(m)``. For a block frequency ``κ`` and the
``N_y·N_x`` frequencies ``ω = κ + β·M`` that share it, the forward is one small complex matrix
product (the polyphase form)::

    F[κ, β] = Σ_{z,m} S[κ, β, (z, m)] · G_{z,m}[κ]           (N_y N_x × n_z s_y s_x) @ (n_z s_y s_x × B)

followed by ONE inverse real FFT per image and a crop. The back projection is its exact adjoint:
pad ↔ crop, a real FFT of the image, the conjugate transposed matrices (``Σ_β conj(S) F``, the fold
that is the adjoint of the tiling, with ``1/(N_y N_x)``) and small inverse FFTs. Only half of the
block frequencies are computed (``κ_x ≤ M_x/2``; the rest follow by Hermitian symmetry).

The grid ``L ≥ max(Y + c, P + k − c)`` (``P`` the last voxel's anchor pixel, ``c = k // 2``) makes the
circular convolution equal the linear one on the image, and kernel taps that can reach no pixel
of the image from any voxel are dropped before the transform (they never contribute), so nothing
wraps. All functions are pure tensor kernels; :class:`FFTPair` makes the two projections one
autograd pair.
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numpy as np
import torch

from lfdeconv.core.voxel_grid import GridAxis, VoxelGrid
from lfdeconv.projector.correlate import depth_to_space, space_to_depth
from lfdeconv.projector.fftproducts import spectra_apply, spectra_apply_adjoint

__all__ = ["FFTGeometry", "fft_geometry", "psf_spectra", "forward_project_fft", "back_project_fft",
           "spectra_nbytes", "fft_flops", "direct_flops", "choose_projection", "FFTPair", "forward_project_fft_pair", "back_project_fft_pair"]


def _smooth(n: int) -> bool:
    """True where ``n`` has no prime factor above 7 (a fast FFT length)."""
    for p in (2, 3, 5, 7):
        while n % p == 0:
            n //= p
    return n == 1


class AxisFFT(NamedTuple):
    """One axis of the FFT grid: ``period`` ``N`` pixels and ``voxels`` ``s`` per lenslet, ``blocks`` ``M``
    lenslets on the circular grid of ``N·M`` pixels, ``n_pixels`` of the image, ``n_voxels`` of the volume,
    and the kernel taps ``lo … hi`` (offsets from the centre) that can reach the image."""

    period: int
    voxels: int
    blocks: int
    n_pixels: int
    n_voxels: int
    kernel: int
    lo: int
    hi: int

    @property
    def length(self) -> int:
        """``L = N·M``: pixels of the circular grid."""
        return self.period * self.blocks

    @property
    def volume_blocks(self) -> int:
        """Lenslets the volume reaches, ``⌈V / s⌉``."""
        return -(-self.n_voxels // self.voxels)


def _axis_fft(axis: GridAxis, kernel: int, n_pixels: int) -> AxisFFT:
    N, s = axis.period, axis.voxels
    V = axis.n_voxels(n_pixels)
    anchors = axis.voxel_anchors()
    last = 0 if V == 0 else ((V - 1) // s) * N + int(anchors[(V - 1) % s])  # anchor pixel of the last voxel
    c = kernel // 2
    lo, hi = max(-c, -last), min(kernel - 1 - c, n_pixels - 1)  # offsets q − P(v) that reach the image
    need = max(n_pixels + c, last + kernel - c, 1)
    M = -(-need // N)
    while not _smooth(M):
        M += 1
    return AxisFFT(N, s, M, int(n_pixels), V, kernel, lo, hi)


class FFTGeometry(NamedTuple):
    """Sizes of one FFT projection: rows and columns (:class:`AxisFFT`) and ``n_z`` depths."""

    y: AxisFFT
    x: AxisFFT
    n_z: int

    @property
    def image_shape(self) -> tuple[int, int]:
        return (self.y.n_pixels, self.x.n_pixels)

    @property
    def volume_shape(self) -> tuple[int, int]:
        return (self.y.n_voxels, self.x.n_voxels)

    @property
    def blocks(self) -> tuple[int, int]:
        """``(M_y, M_x)``: the block grid of the small transforms."""
        return (self.y.blocks, self.x.blocks)

    @property
    def length(self) -> tuple[int, int]:
        """``(L_y, L_x)``: the padded image of the large transform."""
        return (self.y.length, self.x.length)

    @property
    def half(self) -> int:
        """Block frequencies kept along columns, ``M_x // 2 + 1``."""
        return self.x.blocks // 2 + 1

    @property
    def pixel_classes(self) -> int:
        return self.y.period * self.x.period

    @property
    def voxel_channels(self) -> int:
        """``n_z · s_y · s_x``: the columns of each block frequency's matrix."""
        return self.n_z * self.y.voxels * self.x.voxels

    @property
    def spectra_shape(self) -> tuple[int, int, int, int]:
        """``(M_y, M_x // 2 + 1, N_y N_x, n_z s_y s_x)``: the PSF spectra, one matrix per block frequency."""
        return (self.y.blocks, self.half, self.pixel_classes, self.voxel_channels)


def fft_geometry(grid: VoxelGrid, kernel: tuple[int, int], image_shape: tuple[int, int], n_z: int) -> FFTGeometry:
    """The :class:`FFTGeometry` of a PSF with ``kernel`` ``(n_t, n_s)`` on ``grid`` for an image ``(Y, X)``.

    Each axis's block count ``M`` is the smallest 7-smooth whole number with ``N·M ≥ max(Y + c,
    P + k − c)``, so the circular convolution on ``N·M`` pixels equals the linear one on the image.
    """
    Y, X = (int(n) for n in image_shape)
    return FFTGeometry(_axis_fft(grid.y, int(kernel[0]), Y), _axis_fft(grid.x, int(kernel[1]), X), int(n_z))


def spectra_nbytes(geometry: FFTGeometry, itemsize: int) -> int:
    """Bytes of the PSF spectra for a real dtype of ``itemsize`` bytes (their complex entries take two)."""
    return math.prod(geometry.spectra_shape) * 2 * itemsize


def fft_flops(geometry: FFTGeometry, batch: int = 1) -> float:
    """Real floating-point operations of one FFT projection (either direction): transforms and products.

    ``5 n log2 n`` per complex transform of ``n`` points (half for a real one) and 8 per complex
    multiply–add of the block-frequency matrices.
    """
    My, Mx = geometry.blocks
    Ly, Lx = geometry.length
    small = geometry.voxel_channels * 2.5 * My * Mx * math.log2(max(My * Mx, 2))
    large = 2.5 * Ly * Lx * math.log2(max(Ly * Lx, 2))
    products = 8.0 * math.prod(geometry.spectra_shape)
    return batch * (small + large) + products * max(batch, 1)


@functools.lru_cache(maxsize=8)
def _layout_tables(geometry: FFTGeometry, device: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gather tables between a half spectrum ``(L_y, L_x//2+1)`` and the polyphase layout ``(M_y, M_x//2+1, N_y, N_x)``.

    Returns ``(half_index, half_conj, poly_index, poly_conj)``: entry ``i`` of the half spectrum is
    entry ``half_index[i]`` of the flat polyphase layout, conjugated where ``half_conj[i]``, and the
    other way round. A conjugate stands for the frequency ``−ω`` (Hermitian symmetry of real signals).
    """
    (Ny, My), (Nx, Mx) = (geometry.y.period, geometry.y.blocks), (geometry.x.period, geometry.x.blocks)
    Ly, Lx, K = Ny * My, Nx * Mx, geometry.half
    Lh = Lx // 2 + 1

    def poly_flat(wy: np.ndarray, wx: np.ndarray) -> np.ndarray:
        return (((wy % My) * K + wx % Mx) * Ny + wy // My) * Nx + wx // Mx

    wy, wx = np.meshgrid(np.arange(Ly), np.arange(Lh), indexing="ij")
    half_conj = wx % Mx >= K  # only κ_x < K is stored: take −ω there
    half_index = np.where(half_conj, poly_flat((-wy) % Ly, (-wx) % Lx), poly_flat(wy, wx))
    ky, kx, by, bx = np.meshgrid(np.arange(My), np.arange(K), np.arange(Ny), np.arange(Nx), indexing="ij")
    wy, wx = ky + by * My, kx + bx * Mx
    poly_conj = wx >= Lh  # only ω_x ≤ L_x / 2 is stored: take −ω there
    poly_index = np.where(poly_conj, ((-wy) % Ly) * Lh + (-wx) % Lx, wy * Lh + wx)
    to = functools.partial(torch.as_tensor, device=device)
    return (to(half_index.reshape(-1)), to(half_conj.reshape(-1, 1)), to(poly_index.reshape(-1)),
            to(poly_conj.reshape(-1, 1)))


def _gather(values: torch.Tensor, index: torch.Tensor, conj: torch.Tensor) -> torch.Tensor:
    """``values[index]`` (rows of a 2-D tensor), conjugated where ``conj``."""
    out = values.index_select(0, index)
    return torch.where(conj, out.conj(), out)


def _polyphase_from_half(R: torch.Tensor, geometry: FFTGeometry) -> torch.Tensor:
    """Half spectra ``(C, L_y, L_x // 2 + 1)`` of real images → ``(M_y, M_x // 2 + 1, N_y N_x, C)``.

    Entry ``[κ_y, κ_x, (β_y, β_x), c]`` is the full spectrum at ``ω = (κ_y + β_y M_y, κ_x + β_x M_x)``;
    frequencies beyond ``L_x / 2`` come from Hermitian symmetry, ``R[ω] = conj(R[−ω])``.
    """
    C = R.shape[0]
    _, _, index, conj = _layout_tables(geometry, str(R.device))
    Q = _gather(R.reshape(C, -1).T, index, conj)
    return Q.view(*geometry.spectra_shape[:3], C)


def _half_from_polyphase(P: torch.Tensor, geometry: FFTGeometry) -> torch.Tensor:
    """The inverse layout of :func:`_polyphase_from_half`: ``(M_y, M_x // 2 + 1, N_y N_x, C)`` → ``(C, L_y, L_x // 2 + 1)``."""
    C = P.shape[-1]
    index, conj, _, _ = _layout_tables(geometry, str(P.device))
    F = _gather(P.reshape(-1, C), index, conj)
    return F.T.reshape(C, geometry.y.length, geometry.x.length // 2 + 1)


def _phase_ramp(length: int, shifts: list[int], frequencies: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``exp(−2πi·ω·t / L)`` for each shift ``t`` and frequency ``ω``: ``(len(shifts), *frequencies.shape)``, the DFT of a circular shift."""
    t = torch.tensor(shifts, dtype=torch.float64, device=frequencies.device).view(-1, *([1] * frequencies.ndim))
    angle = (-2 * math.pi / length) * ((t * frequencies.to(torch.float64)) % length)
    return torch.polar(torch.ones_like(angle), angle).to(dtype)


def _depth_spectra(Hz: torch.Tensor, geometry: FFTGeometry, out: torch.Tensor) -> None:
    """One depth's kernels ``(s_y, s_x, n_t, n_s)`` → their spectra, written into ``out`` ``(M_y, M_x//2+1, N_y, N_x, s_y s_x)`` (a view).

    Kernel tap offset ``d`` (from the centre) of class ``m`` sits on pixel ``(o(m) + d) mod L``; only
    the offsets ``lo … hi`` that can reach the image are kept, so no two taps share a pixel. The kept
    block is transformed zero-padded to ``L`` (columns on its rows only, then rows), keeping only the
    frequencies the polyphase layout reads (``κ_x ≤ M_x / 2``), and shifted to ``o(m) + lo`` by a phase ramp.
    """
    sy, sx, n_t, n_s = Hz.shape
    ay, ax = geometry.y, geometry.x
    (Ny, My), (Nx, Mx) = (ay.period, ay.blocks), (ax.period, ax.blocks)
    Ly, Lx, K, C = ay.length, ax.length, geometry.half, sy * sx
    if ay.lo > ay.hi or ax.lo > ax.hi:
        out.zero_()
        return
    cy, cx = n_t // 2, n_s // 2
    block = Hz[:, :, ay.lo + cy : ay.hi + cy + 1, ax.lo + cx : ax.hi + cx + 1]
    cdtype = out.dtype
    wx = torch.arange(Nx, device=Hz.device).view(-1, 1) * Mx + torch.arange(K, device=Hz.device)  # (N_x, K)
    shift_x = _phase_ramp(Lx, [int(o) + ax.lo for o in GridAxis(Nx, sx).voxel_anchors()], wx, cdtype).view(1, sx, 1, Nx, K)
    cols = torch.fft.fft(block, n=Lx, dim=-1).view(sy, sx, -1, Nx, Mx)[..., :K] * shift_x  # ω_x = β_x M_x + κ_x
    wy = torch.arange(Ly, device=Hz.device)
    shift_y = _phase_ramp(Ly, [int(o) + ay.lo for o in GridAxis(Ny, sy).voxel_anchors()], wy, cdtype)  # (s_y, L_y)
    rows = cols.permute(0, 1, 3, 4, 2).contiguous()  # (s_y, s_x, N_x, K, kept rows): transform along the last axis
    spec = torch.fft.fft(rows, n=Ly, dim=-1) * shift_y.view(sy, 1, 1, 1, Ly)  # ω_y = β_y M_y + κ_y
    out.copy_(spec.view(C, Nx, K, Ny, My).permute(4, 2, 3, 1, 0))


def psf_spectra(H: torch.Tensor, grid: VoxelGrid, image_shape: tuple[int, int]) -> torch.Tensor:
    """The PSF spectra of ``H`` ``(n_z, s_y, s_x, n_t, n_s)`` for images ``(Y, X)``: ``(M_y, M_x//2+1, N_y N_x, n_z s_y s_x)``.

    Complex in ``H``'s precision (complex64 for float32), built one depth at a time (transient
    memory about ``2 s_y s_x`` half-spectra of the padded image; each depth is written in place). Column ``(z, m_y, m_x)`` is the DFT
    of kernel ``H[z, m_y, m_x]`` centred on the anchor pixel of class ``m``.
    """
    H = H.detach()
    n_z = int(H.shape[0])
    geometry = fft_geometry(grid, (int(H.shape[3]), int(H.shape[4])), image_shape, n_z)
    per_depth = geometry.y.voxels * geometry.x.voxels
    cdtype = torch.complex128 if H.dtype == torch.float64 else torch.complex64
    S = torch.empty(geometry.spectra_shape, dtype=cdtype, device=H.device)
    by_depth = S.view(*geometry.spectra_shape[:2], geometry.y.period, geometry.x.period, n_z, per_depth)
    for z in range(n_z):
        _depth_spectra(H[z], geometry, by_depth[:, :, :, :, z])
    return S


def forward_project_fft(volume: torch.Tensor, spectra: torch.Tensor, geometry: FFTGeometry) -> torch.Tensor:
    """The forward model by FFT: ``volume`` ``(B, n_z, V_y, V_x)`` → image ``(B, Y, X)`` (no gain, no background).

    ``spectra`` from :func:`psf_spectra` for ``geometry``; equals
    :func:`lfdeconv.projector.projection.forward_project` to rounding.
    """
    ay, ax = geometry.y, geometry.x
    x = torch.nn.functional.pad(volume, (0, ax.volume_blocks * ax.voxels - ax.n_voxels,
                                         0, ay.volume_blocks * ay.voxels - ay.n_voxels))
    x = space_to_depth(x, (ay.voxels, ax.voxels))  # (B, n_z s_y s_x, A_y, A_x)
    G = torch.fft.rfft2(x, s=geometry.blocks)  # (B, C, M_y, M_x//2+1)
    P = spectra_apply(spectra, G.permute(2, 3, 1, 0))  # (M_y, K, N_y N_x, B)
    F = _half_from_polyphase(P, geometry)
    return torch.fft.irfft2(F, s=geometry.length)[:, : ay.n_pixels, : ax.n_pixels]


def back_project_fft(image: torch.Tensor, spectra: torch.Tensor, geometry: FFTGeometry) -> torch.Tensor:
    """The exact adjoint of :func:`forward_project_fft`: ``image`` ``(B, Y, X)`` → volume ``(B, n_z, V_y, V_x)``.

    Zero pad to ``(L_y, L_x)`` (the adjoint of the crop), a real FFT, per block frequency the
    conjugate transposed matrix ``S[κ]ᴴ`` over the ``N_y N_x`` frequencies that fold onto ``κ``
    (the adjoint of the tiling, scaled by ``1/(N_y N_x)``), small inverse real FFTs and the crop
    to the volume (the adjoint of its zero padding).
    """
    ay, ax = geometry.y, geometry.x
    R = torch.fft.rfft2(image, s=geometry.length)  # (B, L_y, L_x//2+1)
    Q = _polyphase_from_half(R, geometry)  # (M_y, K, N_y N_x, B)
    G = spectra_apply_adjoint(spectra, Q)  # (M_y, K, C, B)
    G = G.permute(3, 2, 0, 1) / geometry.pixel_classes  # (B, C, M_y, K)
    x = torch.fft.irfft2(G, s=geometry.blocks)[..., : ay.volume_blocks, : ax.volume_blocks]
    return depth_to_space(x, (ay.voxels, ax.voxels))[..., : ay.n_voxels, : ax.n_voxels]


class FFTPair(NamedTuple):
    """PSF spectra and their geometry: one forward/back pair for images of ``geometry.image_shape``."""

    spectra: torch.Tensor
    geometry: FFTGeometry


class _ProjectFFT(torch.autograd.Function):
    """:func:`forward_project_fft` whose vector–Jacobian product is :func:`back_project_fft`."""

    @staticmethod
    def forward(volume: torch.Tensor, pair: FFTPair) -> torch.Tensor:  # type: ignore[override]
        return forward_project_fft(volume, pair.spectra, pair.geometry)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:  # type: ignore[override]
        ctx.pair = inputs[1]

    @staticmethod
    def backward(ctx, grad_image: torch.Tensor):  # type: ignore[override]
        return _BackProjectFFT.apply(grad_image, ctx.pair), None

    @staticmethod
    def jvp(ctx, tangent_volume: torch.Tensor, _tangent_pair=None) -> torch.Tensor:  # type: ignore[override]
        return _ProjectFFT.apply(tangent_volume, ctx.pair)


class _BackProjectFFT(torch.autograd.Function):
    """:func:`back_project_fft` whose vector–Jacobian product is :func:`forward_project_fft`."""

    @staticmethod
    def forward(image: torch.Tensor, pair: FFTPair) -> torch.Tensor:  # type: ignore[override]
        return back_project_fft(image, pair.spectra, pair.geometry)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:  # type: ignore[override]
        ctx.pair = inputs[1]

    @staticmethod
    def backward(ctx, grad_volume: torch.Tensor):  # type: ignore[override]
        return _ProjectFFT.apply(grad_volume, ctx.pair), None

    @staticmethod
    def jvp(ctx, tangent_image: torch.Tensor, _tangent_pair=None) -> torch.Tensor:  # type: ignore[override]
        return _BackProjectFFT.apply(tangent_image, ctx.pair)


def forward_project_fft_pair(volume: torch.Tensor, pair: FFTPair) -> torch.Tensor:
    """:func:`forward_project_fft` as an autograd function whose gradient is :func:`back_project_fft` (no activations kept)."""
    return _ProjectFFT.apply(volume, pair)


def back_project_fft_pair(image: torch.Tensor, pair: FFTPair) -> torch.Tensor:
    """:func:`back_project_fft` as an autograd function whose gradient is :func:`forward_project_fft`."""
    return _BackProjectFFT.apply(image, pair)


#: Time of one FFT-path flop (:func:`fft_flops`) in units of one direct GEMM flop: the block-frequency
#: products are matrix–vector products that stream the spectra from memory once per image.
#: Measured on 2 cores (docs/benchmarks.md): 4.9 on issue 18's full frame (10 RL iterations,
#: ``scripts/bench_frame.py``; its direct GEMMs ran at about 0.4 of the matmul rate) and 15 on the
#: vesicle's 224² geometry (a forward and a back projection; GEMMs at 0.86 of it); 10 between them.
FFT_FLOP_COST = 10.0
#: ``auto`` takes the FFT path only where the model expects it at least this many times faster.
AUTO_FFT_MARGIN = 2.0
#: ``auto`` keeps the direct path on images of fewer pixels than this (1024²): there the direct path
#: is already fast, and existing runs on small frames stay bit for bit what they were.
AUTO_FFT_MIN_PIXELS = 1 << 20


def direct_flops(macs_forward: float, macs_back: float, geometry: FFTGeometry) -> float:
    """Flops of one direct forward plus one back projection: ``2 ×`` the GEMM multiply–adds.

    ``macs_forward`` / ``macs_back`` are per output block (:meth:`~lfdeconv.projector.plan.TapPrefix.macs_per_column`
    of the forward and back weights); the forward has one block per lenslet of the image, the back
    one per lenslet of the volume.
    """
    ay, ax = geometry.y, geometry.x
    image_blocks = -(-ay.n_pixels // ay.period) * -(-ax.n_pixels // ax.period)
    volume_blocks = ay.volume_blocks * ax.volume_blocks
    return 2.0 * (macs_forward * image_blocks + macs_back * volume_blocks)


def choose_projection(macs_forward: float, macs_back: float, geometry: FFTGeometry, itemsize: int, *,
                      memory_limit: int | None = None) -> str:
    """``"fft"`` or ``"direct"`` for ``strategy="auto"``: the cost model of docs/benchmarks.md#fft-strategy-python-scriptsbench_framepy.

    FFT where the image has at least :data:`AUTO_FFT_MIN_PIXELS` pixels, its modelled time
    (:func:`fft_flops` of a forward and a back projection times :data:`FFT_FLOP_COST`) is at least
    :data:`AUTO_FFT_MARGIN` times below the direct GEMMs' (:func:`direct_flops`), and the spectra
    (:func:`spectra_nbytes`) fit in ``memory_limit`` bytes (``None``: no limit). Pure: no timing.
    """
    Y, X = geometry.image_shape
    if Y * X < AUTO_FFT_MIN_PIXELS:
        return "direct"
    if memory_limit is not None and spectra_nbytes(geometry, itemsize) > memory_limit:
        return "direct"
    fft_cost = 2.0 * fft_flops(geometry) * FFT_FLOP_COST
    return "fft" if fft_cost * AUTO_FFT_MARGIN < direct_flops(macs_forward, macs_back, geometry) else "direct"
