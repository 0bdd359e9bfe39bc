"""Sampling rules of the PSF simulation: how finely the field is sampled, how large each window is.

The field is sampled ``q`` times per pixel and axis. ``f_max = NA/(M·λ) + h/(λ·f_microlens)``
is the highest local spatial frequency of the field behind the lenslets (``h`` the lenslet's half
extent along that axis); ``q ≤ 2·f_max·pixel`` aliases and is refused. By default the spacing is at
most :data:`NYQUIST_FRACTION` of the Nyquist spacing, which keeps the patterns within 1 % of those at
twice the sampling. Sampling at the pixel pitch aliases whenever ``q > 1`` is needed.

Each depth is propagated on a window (:class:`WindowAxis` per axis) of the kept kernel plus a
guard band (:func:`guard_um`), padded to a fast FFT length (:func:`fft_size`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import torch

from lfdeconv.core.resources import check_memory, format_bytes
from lfdeconv.core.voxel_grid import hex_voxels, voxel_grid
from lfdeconv.simulate.microlens import lenslet_circumradius_um, lenslet_half_extent_um
from lfdeconv.simulate.params import OpticsParams

__all__ = [
    "FFT_MULTIPLE", "FFT_PRIMES", "NYQUIST_FRACTION", "WindowAxis", "choose_oversampling", "fft_size", "guard_um",
    "minimum_oversampling", "predicted_support_radius_um", "required_oversampling", "PSFSizeEstimate",
    "estimate_psf_size", "check_simulation_memory",
]

#: Largest sample spacing as a fraction of the Nyquist spacing ``1 / (2·f_max)`` chosen by default.
NYQUIST_FRACTION = 0.35


def _max_frequency_px(optics: OpticsParams) -> float:
    """``2·f_max·pixel``: the Nyquist sample count per pixel of the field behind the lenslets."""
    f_nip = optics.na / (optics.magnification * optics.wavelength_um)
    half_y, half_x = lenslet_half_extent_um(optics.pitch_um, optics.grid)
    lens = 1.0 / (optics.wavelength_um * optics.f_microlens_um)
    dy, dx = optics.pixel_size_um
    return max(2.0 * (f_nip + half_y * lens) * dy, 2.0 * (f_nip + half_x * lens) * dx)


def minimum_oversampling(optics: OpticsParams) -> int:
    """Smallest samples-per-pixel ``q`` (per axis) at which the field behind the lenslets is not aliased.

    ``q > 2·f_max·pixel`` with ``f_max = NA/(M·λ) + h/(λ·f_microlens)`` along each axis (``h`` the
    lenslet's half extent). Coarser grids are refused unless ``allow_aliasing``.
    """
    return math.floor(_max_frequency_px(optics)) + 1


def required_oversampling(optics: OpticsParams) -> int:
    """Samples per pixel chosen by default: spacing at most :data:`NYQUIST_FRACTION` of Nyquist.

    The phase of a fill-factor-one array has kinks where lenslets meet; the transfer-function step
    then converges like ``δ^1.5`` rather than spectrally, and this margin keeps the change of the
    patterns under a doubling of the sampling below 1 % (see the refinement test).
    """
    return max(minimum_oversampling(optics), math.ceil(_max_frequency_px(optics) / NYQUIST_FRACTION))


def predicted_support_radius_um(optics: OpticsParams, depth_um: float) -> float:
    """Radius (µm, sensor plane, from the voxel) that holds a depth's pattern, by geometric optics.

    NIP blur ``M·|z|·tan α``, plus the farthest lenslet centre that the blur touches, plus the
    spread behind a lenslet ``d·NA/M + |1 − d/f|·r_cell``, plus a diffraction margin of three
    Airy diameters of the NIP spot and two pixels.
    """
    z = abs(depth_um + optics.defocus_offset_um)
    tan_a = optics.na / math.sqrt(optics.immersion_index ** 2 - optics.na ** 2)
    d, f = optics.sensor_distance_um, optics.f_microlens_um
    r_cell = lenslet_circumradius_um(optics.pitch_um, optics.grid)
    spread = d * optics.na / optics.magnification + abs(1.0 - d / f) * r_cell
    margin = 3.0 * 1.22 * optics.wavelength_um * optics.magnification / optics.na + 2.0 * max(optics.pixel_size_um)
    return optics.magnification * z * tan_a + r_cell + spread + margin


def guard_um(optics: OpticsParams) -> float:
    """Band around the kept kernel into which light may walk during propagation (µm)."""
    return optics.sensor_distance_um * optics.na / optics.magnification + 0.5 * optics.pitch_um



def choose_oversampling(optics: OpticsParams, oversampling: int | None, allow_aliasing: bool) -> tuple[int, int]:
    """``(q, q_needed)``: the samples per pixel to use and the least unaliased count.

    ``oversampling`` None picks :func:`required_oversampling`; a value below
    :func:`minimum_oversampling` raises ``ValueError`` unless ``allow_aliasing``.
    """
    q_needed = minimum_oversampling(optics)
    if oversampling is None:
        q = required_oversampling(optics)
    else:
        q = int(oversampling)
        if q < 1:
            raise ValueError(f"oversampling: {oversampling} must be at least 1")
        if q < q_needed and not allow_aliasing:
            raise ValueError(
                f"oversampling: {q} sample(s) per pixel is too coarse; the field behind the lenslets "
                f"has spatial frequencies up to NA/(Mλ) + h/(λf) and needs at least {q_needed} "
                f"(pass oversampling=None to choose it automatically)")
    return q, q_needed


#: FFT sizes: the smallest multiple of 8 with no prime factor above 5 at or above the needed length.
#: Measured with MKL (torch's CPU FFT), these run ~40 % faster per window than the former odd sizes
#: ``(2W + 1)·q`` with factors up to 13, the size increase included (scripts/bench_psf.py).
FFT_MULTIPLE = 8
FFT_PRIMES = (2, 3, 5)


def _smooth(n: int) -> bool:
    for p in FFT_PRIMES:
        while n % p == 0:
            n //= p
    return n == 1


def fft_size(n: int) -> int:
    """Smallest ``N ≥ n`` that is a multiple of :data:`FFT_MULTIPLE` with prime factors in :data:`FFT_PRIMES`."""
    m = max(1, -(-int(n) // FFT_MULTIPLE))
    while not _smooth(m * FFT_MULTIPLE):
        m += 1
    return m * FFT_MULTIPLE


@dataclass(frozen=True)
class WindowAxis:
    """One axis of a simulation window: ``2W + 1`` pixels of ``q`` samples, centred on the voxel's
    pixel, inside an FFT grid of ``n`` samples (``lo`` extra samples before, the rest after)."""

    half: int      # W, pixels each side of the voxel's pixel
    q: int
    n: int         # FFT length
    lo: int        # extra samples before the (2W + 1)·q pixel samples

    @staticmethod
    def make(box: int, guard: int, q: int) -> "WindowAxis":
        """The axis of a ``box``-pixel half kernel plus ``guard`` pixels, ``q`` samples per pixel."""
        half = box + guard
        core = (2 * half + 1) * q
        n = fft_size(core)
        return WindowAxis(half, q, n, (n - core) // 2)

    @property
    def hi(self) -> int:
        """Extra samples after the pixel samples."""
        return self.n - (2 * self.half + 1) * self.q - self.lo

    def positions(self, step_um: float, dtype: torch.dtype, device: Any) -> torch.Tensor:
        """Sample positions (µm) relative to the voxel pixel's centre, symmetric about 0 when
        ``lo == hi``: the ``n`` samples of :meth:`symmetric_positions` from ``hi − lo`` on."""
        return self.symmetric_positions(step_um, dtype, device)[self.hi - self.lo:][:self.n]

    def symmetric_positions(self, step_um: float, dtype: torch.dtype, device: Any) -> torch.Tensor:
        """``(2W + 1)·q + 2·hi`` sample positions, symmetric about the voxel pixel's centre."""
        count = (2 * self.half + 1) * self.q + 2 * self.hi
        i = torch.arange(count, dtype=dtype, device=device)
        return ((i - self.hi + 0.5) / self.q - self.half - 0.5) * step_um

    def box_slice(self, box: int) -> slice:
        """Samples of the pixels ``−box − 1 … box + 1`` around the voxel's pixel."""
        start = self.lo + (self.half - box - 1) * self.q
        return slice(start, start + (2 * box + 3) * self.q)


@dataclass(frozen=True)
class PSFSizeEstimate:
    """The shape and size of a PSF before it is simulated, from the optics and the depths alone.

    ``shape`` is ``(n_z, n_y, n_x, n_t, n_s)``: the voxel classes, and the kernel of the widest
    depth's geometric support (:func:`predicted_support_radius_um`). That is a low estimate: the
    simulated support at the default threshold measured 0.96-1.2x its width on square grids (the
    ``small`` preset, the vesicle's optics at 8 px per lenslet: 141 px for 127) and 2x on the ``hex``
    preset, so a refusal stops only a PSF that would not fit (to within a few per cent). ``nbytes`` is ``H``'s
    size; ``peak_bytes`` the simulation's peak (the depths' kernels and ``H`` stacked from them, 2 ``nbytes``).
    """

    shape: tuple[int, int, int, int, int]
    itemsize: int

    @property
    def nbytes(self) -> int:
        """Bytes of ``H``: ``n_z · n_y · n_x · n_t · n_s · itemsize``."""
        n_z, n_y, n_x, n_t, n_s = self.shape
        return n_z * n_y * n_x * n_t * n_s * self.itemsize

    @property
    def peak_bytes(self) -> int:
        """Bytes held at the simulation's peak: the kernels of every depth and their stack, ``H``."""
        return 2 * self.nbytes

    def describe(self) -> str:
        """``3000 depths x 8 x 8 classes x 171 x 171 px kernels (float32): H 2.6 GiB``."""
        n_z, n_y, n_x, n_t, n_s = self.shape
        dtype = {4: "float32", 8: "float64"}.get(self.itemsize, f"{self.itemsize}-byte values")
        return (f"{n_z} depths x {n_y} x {n_x} classes x {n_t} x {n_s} px kernels ({dtype}): "
                f"H {format_bytes(self.nbytes)}")


def estimate_psf_size(optics: OpticsParams, depths_um: Sequence[float], *,
                      kernel_shape: tuple[int, int] | None = None,
                      voxels_per_lenslet: int | tuple[int, int] | None = None, itemsize: int = 4) -> PSFSizeEstimate:
    """The shape and bytes of the PSF that :func:`~lfdeconv.simulate.simulate_psf` would simulate (nothing is computed).

    The classes are the lenslet period (or ``voxels_per_lenslet``); the kernel ``kernel_shape``
    where given, else ``2 ⌈r / pixel⌉ + 1`` per axis for the largest :func:`predicted_support_radius_um`
    ``r`` of the depths (square on a square grid of square pixels, as the simulation makes it).
    """
    period = optics.period
    if voxels_per_lenslet is not None and optics.grid == "hex" and not isinstance(voxels_per_lenslet, (tuple, list)):
        voxels_per_lenslet = hex_voxels(period, int(voxels_per_lenslet))
    n_y, n_x = voxel_grid(period, voxels_per_lenslet).voxels
    if kernel_shape is not None:
        n_t, n_s = (int(v) for v in kernel_shape)
    else:
        radius = max(predicted_support_radius_um(optics, float(z)) for z in depths_um)
        dy, dx = optics.pixel_size_um
        half = (math.ceil(radius / dy), math.ceil(radius / dx))
        if optics.grid == "square" and math.isclose(dy, dx, rel_tol=1e-12):
            half = (max(half), max(half))
        n_t, n_s = 2 * half[0] + 1, 2 * half[1] + 1
    return PSFSizeEstimate((len(depths_um), int(n_y), int(n_x), n_t, n_s), int(itemsize))


def check_simulation_memory(estimate: PSFSizeEstimate, device: Any, advice: str | None = None) -> None:
    """Refuse, in one line, a simulation whose peak (:attr:`PSFSizeEstimate.peak_bytes`) cannot fit in memory.

    ``advice`` says what to change (default: the arguments of :func:`~lfdeconv.simulate.simulate_psf`).
    """
    advice = advice or ("simulate fewer depths, fewer voxels per lenslet (voxels_per_lenslet), a smaller "
                        "kernel_shape, or optics with fewer pixels per lenslet")
    device = torch.device(device) if device is not None else torch.device("cpu")
    check_memory(estimate.peak_bytes, f"simulating the PSF ({estimate.describe()} at least, twice that while its "
                 "depths are stacked)", device, advice)
