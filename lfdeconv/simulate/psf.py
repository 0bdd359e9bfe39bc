"""Wave-optics light-field PSF (Broxton et al. 2013) in the SPEC layout, computing only what is asked.

Chain, per requested depth:

1. NIP field of the point source from the Debye integral (:mod:`.debye`), centred on the voxel;
2. times the microlens array's phase (:mod:`.microlens`), placed for the voxel's class;
3. propagated to the sensor by the transfer-function method (:mod:`.propagate`);
4. intensity integrated over each sensor pixel;
5. cropped to the depth's support and stored in ``H[z, a, b]`` (``(n_z, n_y, n_x, n_t, n_s)``).

Conventions: voxel ``(y, x)`` lies over pixel ``(y, x)``; its class is ``(y mod n_y, x mod n_x)``;
the lattice starts at pixel 0, so the origin lenslet's cell is pixels ``0 … n − 1`` and its axis
is at ``((n_y − 1)/2, (n_x − 1)/2)`` (a pixel centre for odd periods, a pixel edge for even ones);
the kernel is centred on the voxel's own pixel. Depths are object-space offsets from the native
focal plane, ``z > 0`` farther from the objective. Intensities are in units of the emitted power
(an isotropic emitter of power 1), so each pattern sums to the fraction of the light that the
sensor collects.

Sampling: the field is sampled ``q`` times per pixel and axis. ``f_max = NA/(M·λ) + h/(λ·f_microlens)``
is the highest local spatial frequency of the field behind the lenslets (``h`` the lenslet's half
extent along that axis); ``q ≤ 2·f_max·pixel`` aliases and is refused. By default the spacing is at
most :data:`NYQUIST_FRACTION` of the Nyquist spacing, which keeps the patterns within 1 % of those at
twice the sampling. Sampling at the pixel pitch aliases whenever ``q > 1`` is needed.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence, Union

import torch
import torch.nn.functional as F

from lfdeconv.simulate.debye import collected_fraction, native_image_field
from lfdeconv.simulate.microlens import (
    nearest_offset,
    lenslet_circumradius_um,
    lenslet_half_extent_um,
    microlens_transmittance,
    square_microlens_factors,
)
from lfdeconv.simulate.params import OpticsParams, load_optics
from lfdeconv.simulate.propagate import pixel_intensity, transfer_function
from lfdeconv.core.voxel_grid import VoxelGrid, hex_voxels, voxel_grid
from lfdeconv.simulate.symmetry import ClassOp, apply_to_kernel, class_orbits, symmetry_group, voxel_class_orbits

Scalar = Union[float, torch.Tensor]

#: Parameters that may be replaced by tensors (for gradients) in :func:`simulate_psf`.
DIFFERENTIABLE_PARAMETERS = (
    "magnification", "na", "wavelength_um", "immersion_index", "pitch_um", "f_microlens_um",
    "microlens_distance_um", "defocus_offset_um",
)

_MAX_GROWTHS = 3

#: Margin of the kept box over the probe's support: the larger of this many pixels and this fraction.
PROBE_MARGIN_PX = 2
PROBE_MARGIN_REL = 0.0


@dataclass(frozen=True)
class SimulatedPSF:
    """A simulated light-field PSF and its bookkeeping.

    Attributes
    ----------
    H : (n_z, n_y, n_x, n_t, n_s) tensor, SPEC layout; power per pixel in units of emitted power.
    depths_um : the requested depths (object space, µm), one per ``H[z]``.
    supports : per depth, the ``(rows, cols)`` of its cropped kernel (odd), centred in ``(n_t, n_s)``.
    collected_fraction : (n_z, n_y, n_x) sum of each pattern (after cropping).
    collected_fraction_theory : ``(1 − cos α) / 2``, the fraction inside the aperture cone.
    cropped_energy : (n_z, n_y, n_x) power dropped by cropping to the support.
    truncated_energy : (n_z, n_y, n_x) power of the NIP field outside the simulated window
        (``theory − window sum``; diffraction tails that would land farther away).
    clamped_energy : (n_z, n_y, n_x) power removed by the optional relative clamp (zeros if none).
    pixel_um : effective pixel size ``(dy, dx)`` at the microlens focal plane.
    period : ``(n_y, n_x)`` in pixels.
    lenslet_centre_px : pixel of the period cell nearest the origin lenslet's axis (on it for odd
        periods); the axis itself is :attr:`lenslet_axis_px`.
    oversampling : field samples per pixel and axis.
    grid : ``"square"`` or ``"hex"``.
    computed_classes : classes that were simulated (the rest were mirrored / copied).
    optics : the parameters used.
    """

    H: torch.Tensor
    depths_um: tuple[float, ...]
    supports: tuple[tuple[int, int], ...]
    collected_fraction: torch.Tensor
    collected_fraction_theory: float
    cropped_energy: torch.Tensor
    truncated_energy: torch.Tensor
    clamped_energy: torch.Tensor
    pixel_um: tuple[float, float]
    period: tuple[int, int]
    lenslet_centre_px: tuple[int, int]
    oversampling: int
    grid: str
    computed_classes: int
    optics: OpticsParams = field(repr=False)
    voxels_per_lenslet: tuple[int, int] | None = None

    @property
    def voxel_grid(self) -> VoxelGrid:
        """The lateral grid: ``voxels_per_lenslet`` voxels per ``period``-pixel lenslet."""
        return voxel_grid(self.period, self.voxels_per_lenslet)

    @property
    def voxel_um(self) -> tuple[float, float]:
        """Lateral voxel size ``(dy, dx)`` in the sample, µm: the lenslet pitch in the sample over ``s``."""
        per_pixel = self.optics.voxel_pitch_um
        g = self.voxel_grid
        return (per_pixel[0] * g.y.voxel_size_px, per_pixel[1] * g.x.voxel_size_px)

    @property
    def lenslet_axis_px(self) -> tuple[float, float]:
        """The origin lenslet's axis in the period cell, ``((n_y − 1)/2, (n_x − 1)/2)`` pixels."""
        return ((self.period[0] - 1) / 2.0, (self.period[1] - 1) / 2.0)

    @property
    def kernel_shape(self) -> tuple[int, int]:
        """``(n_t, n_s)``."""
        return (int(self.H.shape[-2]), int(self.H.shape[-1]))

    def summary(self) -> str:
        """A few lines describing sizes, sampling and energy bookkeeping."""
        theory = self.collected_fraction_theory
        lines = [
            f"H {tuple(self.H.shape)} ({self.grid} grid, period {self.period}, oversampling {self.oversampling}, "
            f"{self.computed_classes} of {self.H.shape[1] * self.H.shape[2]} classes computed"
            + ("" if self.voxel_grid.native else f", {self.voxel_grid.voxels} voxels per lenslet") + ")",
            f"collected fraction: theory {theory:.5f}, patterns {float(self.collected_fraction.min()):.5f}"
            f"–{float(self.collected_fraction.max()):.5f}",
            f"largest loss per voxel / theory: cropping {float(self.cropped_energy.max()) / theory:.2e}, "
            f"window truncation {float(self.truncated_energy.max()) / theory:.2e}, "
            f"clamp {float(self.clamped_energy.max()) / theory:.2e}",
        ]
        for z, sup in zip(self.depths_um, self.supports):
            lines.append(f"  z = {z:+.2f} µm: support {sup[0]} × {sup[1]} px")
        return "\n".join(lines)


# --------------------------------------------------------------------------- helpers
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


def _guard_um(optics: OpticsParams) -> float:
    """Band around the kept kernel into which light may walk during propagation (µm)."""
    return optics.sensor_distance_um * optics.na / optics.magnification + 0.5 * optics.pitch_um


class _Physics:
    """The continuous optical parameters as tensors (or floats), with overrides applied."""

    def __init__(self, optics: OpticsParams, overrides: Mapping[str, torch.Tensor] | None,
                 dtype: torch.dtype, device: torch.device | str | None) -> None:
        overrides = dict(overrides or {})
        unknown = sorted(set(overrides) - set(DIFFERENTIABLE_PARAMETERS))
        if unknown:
            raise ValueError(f"overrides: {unknown[0]!r} is not one of {list(DIFFERENTIABLE_PARAMETERS)}")
        values: dict[str, Any] = {}
        for name in DIFFERENTIABLE_PARAMETERS:
            if name in overrides:
                values[name] = torch.as_tensor(overrides[name], device=device).to(dtype).reshape(())
            elif name == "microlens_distance_um" and optics.microlens_distance_um is None:
                values[name] = values["f_microlens_um"] if "f_microlens_um" in values else optics.sensor_distance_um
            else:
                values[name] = float(getattr(optics, name))
        self.values = values
        self.has_pitch_override = "pitch_um" in overrides
        # The structural decisions (windows, sampling) use the float values.
        plain = {k: float(v.detach()) if isinstance(v, torch.Tensor) else float(v) for k, v in values.items()}
        if optics.microlens_distance_um is None and "microlens_distance_um" not in overrides:
            plain["microlens_distance_um"] = None
        self.nominal = optics.replace(**{k: v for k, v in plain.items() if k in (
            "magnification", "na", "wavelength_um", "immersion_index", "f_microlens_um",
            "microlens_distance_um", "defocus_offset_um")})

    def __getattr__(self, name: str) -> Any:
        try:
            return self.__dict__["values"][name]
        except KeyError as exc:
            raise AttributeError(name) from exc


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


def _fft_size(n: int) -> int:
    """Smallest ``N ≥ n`` that is a multiple of :data:`FFT_MULTIPLE` with prime factors in :data:`FFT_PRIMES`."""
    m = max(1, -(-int(n) // FFT_MULTIPLE))
    while not _smooth(m * FFT_MULTIPLE):
        m += 1
    return m * FFT_MULTIPLE


@dataclass(frozen=True)
class _Axis:
    """One axis of a simulation window: ``2W + 1`` pixels of ``q`` samples, centred on the voxel's
    pixel, inside an FFT grid of ``n`` samples (``lo`` extra samples before, the rest after)."""

    half: int      # W, pixels each side of the voxel's pixel
    q: int
    n: int         # FFT length
    lo: int        # extra samples before the (2W + 1)·q pixel samples

    @staticmethod
    def make(box: int, guard: int, q: int) -> "_Axis":
        half = box + guard
        core = (2 * half + 1) * q
        n = _fft_size(core)
        return _Axis(half, q, n, (n - core) // 2)

    @property
    def hi(self) -> int:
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


def _nip_field(physics: "_Physics", optics: OpticsParams, depth_um: float, axes: tuple[_Axis, _Axis],
               offset_px: tuple[float, float], dtype: torch.dtype, device: Any) -> torch.Tensor:
    """NIP field ``(N_y, N_x)`` of the point ``offset_px`` from the voxel pixel's centre."""
    dy, dx = optics.pixel_size_um
    y_sym = axes[0].symmetric_positions(dy, dtype, device) - offset_px[0] * dy
    x_sym = axes[1].symmetric_positions(dx, dtype, device) - offset_px[1] * dx
    z = torch.as_tensor([depth_um], dtype=dtype, device=device) + physics.defocus_offset_um
    nip = native_image_field(
        y_sym, x_sym, z, na=physics.na, magnification=physics.magnification,
        wavelength_um=physics.wavelength_um, immersion_index=physics.immersion_index,
        apodization=optics.apodization)[0]
    (ay, ax) = axes
    return nip[ay.hi - ay.lo:ay.hi - ay.lo + ay.n, ax.hi - ax.lo:ax.hi - ax.lo + ax.n]


def _class_patterns(
    physics: "_Physics",
    optics: OpticsParams,
    depth_um: float,
    classes: Sequence[tuple[int, int]],
    box: tuple[int, int],
    guard: tuple[int, int],
    q: int,
    dtype: torch.dtype,
    device: torch.device | str | None,
    transfer_cache: dict,
    max_chunk_elements: int,
    offset_px: tuple[float, float] = (0.0, 0.0),
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sensor patterns of one depth for the given classes, cropped to ``(2·box_t+1) × (2·box_s+1)`` pixels.

    ``classes`` are the pixels the kernels are centred on; the point source sits ``offset_px``
    (rows, columns; |·| ≤ ½) from that pixel's centre (0 on one grid; a coarser voxel's centre
    otherwise). The field is propagated on a window of ``box + guard`` pixels each side (more up to
    the next fast FFT size); only the kept pixels (and one more each side, for the pixel
    integration's end correction) are integrated.

    Returns
    -------
    patterns : (len(classes), 2·box_t+1, 2·box_s+1) real tensor, power per pixel, centred on each
        voxel's pixel.
    window_power : (len(classes),) power on the whole propagation window (detached; Parseval).
    """
    dy, dx = optics.pixel_size_um
    axes = (_Axis.make(box[0], guard[0], q), _Axis.make(box[1], guard[1], q))
    n_y_s, n_x_s = axes[0].n, axes[1].n
    y_rel = axes[0].positions(dy, dtype, device)
    x_rel = axes[1].positions(dx, dtype, device)
    nip = _nip_field(physics, optics, depth_um, axes, offset_px, dtype, device)
    key = (n_y_s, n_x_s, q, dtype)
    if key not in transfer_cache:
        transfer = transfer_function(
            n_y_s, n_x_s, dy / q, dx / q, distance_um=physics.microlens_distance_um,
            wavelength_um=physics.wavelength_um, dtype=dtype, device=device)
        transfer_cache[key] = transfer
        transfer_cache[key, "lossless"] = bool((transfer.detach().abs() > 0).all())
    transfer = transfer_cache[key]
    lossless = transfer_cache[key, "lossless"]
    c_y, c_x = optics.lenslet_axis_px
    origin = (c_y * dy, c_x * dx)
    chunk = max(1, max_chunk_elements // (n_y_s * n_x_s))
    area = (dy / q) * (dx / q)
    if lossless:  # |t| = |T| = 1: every class carries the NIP field's power (Parseval)
        nip_power = nip.detach().real.square().sum() + nip.detach().imag.square().sum()
        window = (nip_power * area).expand(len(classes)).clone()
    if optics.grid == "square" and _FACTORIZE_SQUARE:
        if (key, "T") not in transfer_cache:
            transfer_cache[key, "T"] = transfer.transpose(0, 1).contiguous()
        patterns, spectral = _square_class_patterns(
            physics, nip, classes, y_rel, x_rel, dy, dx, origin, transfer, transfer_cache[key, "T"],
            axes, box, area, chunk, need_power=not lossless)
    else:
        out, spectral = [], []
        sy, sx = axes[0].box_slice(box[0]), axes[1].box_slice(box[1])
        for start in range(0, len(classes), chunk):
            batch = classes[start:start + chunk]
            a = torch.as_tensor([c[0] for c in batch], dtype=dtype, device=device)
            b = torch.as_tensor([c[1] for c in batch], dtype=dtype, device=device)
            y_abs = a[:, None] * dy + y_rel[None, :]
            x_abs = b[:, None] * dx + x_rel[None, :]
            if optics.grid == "square":
                t_y, t_x = square_microlens_factors(
                    y_abs, x_abs, pitch_um=physics.pitch_um, f_microlens_um=physics.f_microlens_um,
                    wavelength_um=physics.wavelength_um, origin_um=origin)
                behind = (nip[None] * t_y[:, :, None]) * t_x[:, None, :]
            else:
                behind = nip[None] * microlens_transmittance(
                    y_abs, x_abs, pitch_um=physics.pitch_um, f_microlens_um=physics.f_microlens_um,
                    wavelength_um=physics.wavelength_um, grid=optics.grid, origin_um=origin)
            spectrum = torch.fft.fft2(behind)
            del behind
            spectrum = spectrum * transfer if transfer.requires_grad else spectrum.mul_(transfer)
            if not lossless:
                spectral.append(_spectral_power(spectrum) * area)
            sensor = torch.fft.ifft2(spectrum)[..., sy, sx]
            del spectrum
            out.append(_crop_one(pixel_intensity(sensor, q, area)))
        patterns = torch.cat(out, dim=0)
        spectral = torch.cat(spectral) if spectral else None
    return patterns, (window if lossless else spectral)


def _spectral_power(spectrum: torch.Tensor) -> torch.Tensor:
    """``Σ|x|²`` of each ``(…, N_1, N_2)`` field from its unnormalized 2-D spectrum (detached)."""
    s = spectrum.detach()
    n = s.shape[-1] * s.shape[-2]
    return (s.real.square().sum(dim=(-2, -1)) + s.imag.square().sum(dim=(-2, -1))) / n


def _crop_one(pixels: torch.Tensor) -> torch.Tensor:
    """Drop the outer pixel on each side (it only served the end correction of its neighbour)."""
    return pixels[..., 1:-1, 1:-1]


#: Square grids: share the FFT along one axis between the classes that have the same lenslet
#: factor along it (tests switch this off to compare with the plain 2-D FFT of the product).
_FACTORIZE_SQUARE = True


def _square_class_patterns(physics: "_Physics", nip: torch.Tensor, classes: Sequence[tuple[int, int]],
                           y_rel: torch.Tensor, x_rel: torch.Tensor, dy: float, dx: float,
                           origin: tuple[float, float], transfer: torch.Tensor, transfer_t: torch.Tensor,
                           axes: tuple[_Axis, _Axis], box: tuple[int, int], area: float, chunk: int,
                           need_power: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
    """:func:`_class_patterns` for a square grid, whose transmittance is ``t_a(y)·t_b(x)``.

    ``fft2(U·t_a⊗t_b) = fft_y(t_a · fft_x(U·t_b))``: the FFT along x depends on the class column
    ``b`` only, so it is done once per distinct ``b`` (or along y once per ``a``, whichever has fewer
    distinct values) and shared by that column's classes. The shared half-transform is stored
    transposed so that every per-class FFT runs along contiguous memory.
    Same result as the 2-D FFT of the product to rounding (tested).
    """
    rows_first = len({c[0] for c in classes}) < len({c[1] for c in classes})
    q = axes[0].q
    sy, sx = axes[0].box_slice(box[0]), axes[1].box_slice(box[1])
    # "shared": the axis transformed once per group; "own": the axis transformed per class.
    if rows_first:        # share along y (groups of equal a), per-class factor along x
        field, shared_rel, own_rel, shared_step, own_step = nip.transpose(0, 1), y_rel, x_rel, dy, dx
        shared_origin, own_origin, tf_t = origin[0], origin[1], transfer
        own_slice, shared_slice = sx, sy
    else:                 # share along x (groups of equal b), per-class factor along y
        field, shared_rel, own_rel, shared_step, own_step = nip, x_rel, y_rel, dx, dy
        shared_origin, own_origin, tf_t = origin[1], origin[0], transfer_t
        own_slice, shared_slice = sy, sx
    # tf_t is (N_shared, N_own), matching the transposed spectra.
    shared_key, own_key = (0, 1) if rows_first else (1, 0)
    groups: dict[int, list[int]] = {}
    for index, cls in enumerate(classes):
        groups.setdefault(cls[shared_key], []).append(index)
    scale = (-math.pi) / (physics.wavelength_um * physics.f_microlens_um)

    def factor(index: Sequence[int], rel: torch.Tensor, step: float, centre: float) -> torch.Tensor:
        pos = torch.as_tensor(list(index), dtype=rel.dtype, device=rel.device)[:, None] * step + rel[None, :]
        d = nearest_offset(pos, centre, physics.pitch_um)
        phase = scale * d * d
        return torch.polar(torch.ones_like(phase), phase)

    results: list[torch.Tensor | None] = [None] * len(classes)
    powers: list[torch.Tensor | None] = [None] * len(classes)
    for value, members in groups.items():
        t_shared = factor([value], shared_rel, shared_step, shared_origin)[0]
        # (N_own, N_shared) -> transposed, contiguous (N_shared, N_own)
        half_t = torch.fft.fft(field * t_shared, dim=-1).transpose(0, 1).contiguous()
        for start in range(0, len(members), chunk):
            batch = members[start:start + chunk]
            t_own = factor([classes[i][own_key] for i in batch], own_rel, own_step, own_origin)
            spectrum_t = torch.fft.fft(half_t[None] * t_own[:, None, :], dim=-1)
            spectrum_t = spectrum_t * tf_t if tf_t.requires_grad else spectrum_t.mul_(tf_t)
            if need_power:
                power = _spectral_power(spectrum_t) * area
            # (B, N_shared, N_own); only the box's samples are integrated. (MKL's 2-D transform
            # beats a pruned pair of 1-D ones: the one along the strided axis is ~4x slower.)
            sensor_t = torch.fft.ifft2(spectrum_t)[..., shared_slice, own_slice]
            del spectrum_t
            pixels = pixel_intensity(sensor_t, q, area)        # (B, shared, own) pixels
            del sensor_t
            if not rows_first:
                pixels = pixels.transpose(-2, -1)
            pixels = _crop_one(pixels)
            for i, index in enumerate(batch):
                results[index] = pixels[i]
                if need_power:
                    powers[index] = power[i]
    return (torch.stack(results, dim=0),  # type: ignore[arg-type]
            torch.stack(powers, dim=0) if need_power else None)  # type: ignore[arg-type]


def _support(patterns: torch.Tensor, threshold: float) -> tuple[int, int]:
    """Half-sizes ``(r_t, r_s)`` of the centred box holding every value above ``threshold·max``."""
    peak = patterns.detach().amax()
    mask = patterns.detach() > threshold * peak
    rows = mask.flatten(0, -3).any(dim=0).any(dim=1).nonzero().flatten()
    cols = mask.flatten(0, -3).any(dim=0).any(dim=0).nonzero().flatten()
    w_t = (patterns.shape[-2] - 1) // 2
    w_s = (patterns.shape[-1] - 1) // 2
    if rows.numel() == 0:
        return (0, 0)
    r_t = int(max(w_t - int(rows.min()), int(rows.max()) - w_t))
    r_s = int(max(w_s - int(cols.min()), int(cols.max()) - w_s))
    return (r_t, r_s)


def _centre_crop(x: torch.Tensor, half: tuple[int, int]) -> torch.Tensor:
    w_t = (x.shape[-2] - 1) // 2
    w_s = (x.shape[-1] - 1) // 2
    r_t, r_s = half
    return x[..., w_t - r_t:w_t + r_t + 1, w_s - r_s:w_s + r_s + 1]


def simulate_psf(
    optics: Union[OpticsParams, str, Mapping[str, Any]],
    depths_um: Sequence[float] | torch.Tensor,
    *,
    support_threshold: float = 1e-3,
    kernel_shape: tuple[int, int] | None = None,
    oversampling: int | None = None,
    allow_aliasing: bool = False,
    use_symmetry: bool = True,
    clamp_relative: float | None = None,
    overrides: Mapping[str, torch.Tensor] | None = None,
    dtype: torch.dtype | str = torch.float32,
    device: torch.device | str | None = None,
    max_chunk_elements: int = 1 << 22,
    voxels_per_lenslet: int | tuple[int, int] | None = None,
) -> SimulatedPSF:
    """Simulate the wave-optics light-field PSF ``H`` for the requested depths.

    Parameters
    ----------
    optics : :class:`OpticsParams`, a preset name, a YAML path or a mapping.
    depths_um : (n_z,) object-space depths in µm (``z > 0`` farther from the objective); only these
        are computed, each on a window sized for its own blur.
    support_threshold : each depth's kernel is cropped to the centred box holding every value above
        ``support_threshold × (that depth's maximum)``; the dropped power is reported.
    kernel_shape : force ``(n_t, n_s)`` (odd) for every depth instead of cropping to the support.
    oversampling : field samples per pixel and axis; ``None`` picks :func:`required_oversampling`;
        values below :func:`minimum_oversampling` (aliased) raise ``ValueError``.
    allow_aliasing : accept an aliased ``oversampling`` (for comparisons only).
    use_symmetry : compute each symmetry orbit of classes once and mirror / copy the rest.
    clamp_relative : optionally zero values below ``clamp_relative × (depth maximum)``; the removed
        power is reported in ``clamped_energy``.
    overrides : tensors replacing optical parameters (names in :data:`DIFFERENTIABLE_PARAMETERS`)
        so that gradients flow to them; sampling and windows follow their current values.
    dtype : real dtype of the computation and of ``H``: ``float32`` (the default) or ``float64``
        (or their names). Single precision changes H by under 1e-5 of its peak (README, "PSF
        simulation speed"; ``scripts/psf_precision.py``), far below the sampling's 1 %.
    device : torch device.
    max_chunk_elements : bound on complex samples held per FFT batch (memory).
    voxels_per_lenslet : ``s`` (or ``(s_y, s_x)``) voxels per lenslet and axis, ``1 ≤ s ≤ N``;
        ``None`` is one voxel per pixel. ``H`` then has ``s_y × s_x`` voxel classes, each imaging a
        point at its voxel's centre with the kernel centred on the anchor pixel
        (:mod:`lfdeconv.core.voxel_grid`); only those classes are computed (fewer still by symmetry).
        On a hexagonal cell one number gives square voxels (:func:`lfdeconv.core.voxel_grid.hex_voxels`).

    Returns
    -------
    SimulatedPSF

    Raises
    ------
    ValueError : ``oversampling`` too coarse, even ``kernel_shape``, or an unknown override.
    """
    optics = load_optics(optics)
    depths = [float(z) for z in (depths_um.tolist() if isinstance(depths_um, torch.Tensor) else depths_um)]
    if not depths:
        raise ValueError("depths_um: at least one depth is needed")
    if isinstance(dtype, str):
        dtype = {"float32": torch.float32, "float64": torch.float64}.get(dtype.removeprefix("torch."), dtype)
    if dtype not in (torch.float32, torch.float64):
        raise ValueError(f"dtype: {dtype!r} must be torch.float32 or torch.float64 (or 'float32' / 'float64')")
    physics = _Physics(optics, overrides, dtype, device)
    nominal = physics.nominal
    q_needed = minimum_oversampling(nominal)
    if oversampling is None:
        q = required_oversampling(nominal)
    else:
        q = int(oversampling)
        if q < 1:
            raise ValueError(f"oversampling: {oversampling} must be at least 1")
        if q < q_needed and not allow_aliasing:
            raise ValueError(
                f"oversampling: {q} sample(s) per pixel is too coarse; the field behind the lenslets "
                f"has spatial frequencies up to NA/(Mλ) + h/(λf) and needs at least {q_needed} "
                f"(pass oversampling=None to choose it automatically)")
    if kernel_shape is not None:
        n_t, n_s = (int(v) for v in kernel_shape)
        if n_t % 2 == 0 or n_s % 2 == 0 or n_t < 1 or n_s < 1:
            raise ValueError(f"kernel_shape: {kernel_shape} must be two odd positive sizes")

    period = optics.period
    centre = optics.lenslet_centre_px
    dy, dx = optics.pixel_size_um
    if voxels_per_lenslet is not None and optics.grid == "hex" and not isinstance(voxels_per_lenslet, (tuple, list)):
        voxels_per_lenslet = hex_voxels(period, int(voxels_per_lenslet))
    grid = voxel_grid(period, voxels_per_lenslet)
    if use_symmetry and not physics.has_pitch_override:
        group = symmetry_group(period, optics.grid, square_pixels=math.isclose(dy, dx, rel_tol=1e-12))
    else:
        group = [ClassOp()]
    if grid.native:
        orbits = class_orbits(period, optics.lenslet_axis_px, group)
    else:
        orbits = voxel_class_orbits(period, grid.voxels, group)
        centre = (grid.y.voxels // 2, grid.x.voxels // 2)  # the voxel class nearest the lenslet axis
    reps = list(orbits)
    anchors = (grid.y.voxel_anchors(), grid.x.voxel_anchors())
    offsets = tuple([(m + 0.5) * a.period / a.voxels - 0.5 - int(o[m]) for m in range(a.voxels)] for a, o in zip(grid, anchors))
    # Guard band: the walk during propagation plus one lenslet period, so that the window's edge
    # (where the NIP field is cut) stays away from the kept pixels; H is then within 1e-4 (small
    # preset) to 1e-6 (lfm_10x_na03) of its peak of H on a much larger window
    # (test_window_truncation_is_below_1e_4_of_the_peak).
    guard = (math.ceil(_guard_um(nominal) / dy) + 1 + period[0],
             math.ceil(_guard_um(nominal) / dx) + 1 + period[1])
    transfer_cache: dict = {}
    theory = collected_fraction(physics.na, physics.immersion_index)

    square = optics.grid == "square" and math.isclose(dy, dx, rel_tol=1e-12)

    def compute(z: float, classes: Sequence[tuple[int, int]], box: tuple[int, int],
                probe: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """Patterns cropped to ``box`` (half-sizes) and the power on the whole window, per class;
        ``probe``: at the probe's sampling and precision."""
        phys, samples, real = (probe_physics, q_probe, probe_dtype) if probe else (physics, q, dtype)
        if grid.native:
            return _class_patterns(phys, optics, z, classes, box, guard, samples, real, device,
                                   transfer_cache, max_chunk_elements)
        # one NIP field per sub-pixel offset of the voxel centres from their anchor pixels
        groups: dict[tuple[float, float], list[int]] = {}
        for i, (a, b) in enumerate(classes):
            groups.setdefault((offsets[0][a], offsets[1][b]), []).append(i)
        parts: list[torch.Tensor | None] = [None] * len(classes)
        powers: list[torch.Tensor | None] = [None] * len(classes)
        for offset, members in groups.items():
            pixels = [(int(anchors[0][classes[i][0]]), int(anchors[1][classes[i][1]])) for i in members]
            out, power = _class_patterns(phys, optics, z, pixels, box, guard, samples, real, device,
                                         transfer_cache, max_chunk_elements, offset_px=offset)
            for j, i in enumerate(members):
                parts[i], powers[i] = out[j], power[j]
        return torch.stack(parts, 0), torch.stack(powers, 0)  # type: ignore[arg-type]

    def per_class(values: torch.Tensor) -> torch.Tensor:
        """Spread one value per representative to ``(s_y, s_x)`` (``(n_y, n_x)`` on one grid)."""
        return _assemble(values[:, None, None], orbits, grid.voxels)[..., 0, 0]

    # The probe: the representatives of the classes on the two lines through the lenslet centre
    # (these reach farthest: the row extent follows the class row, the column extent its column),
    # simulated at the minimum unaliased sampling (a quarter of the cost or less), in single
    # precision (it only decides the box; without overrides, whose gradients it does not need).
    probe_dtype = dtype if overrides else torch.float32
    probe_physics = physics if overrides else _Physics(optics, None, probe_dtype, device)
    probe_classes = [rep for rep, members in orbits.items()
                     if any(c[0] == centre[0] or c[1] == centre[1] for c, _ in members)]
    q_probe = min(q, q_needed)
    # Lenslet images are separated by dark gaps: a support is trusted only when a whole period
    # beyond it (in the probe) is below the threshold, so no farther image can hide behind a gap.
    gap = (period[0], period[1])
    kernels, supports, window_sums, clamped = [], [], [], []
    for z in depths:
        if kernel_shape is not None:
            support = ((n_t - 1) // 2, (n_s - 1) // 2)
            rep_patterns, rep_window = compute(z, reps, support)
        else:
            radius = predicted_support_radius_um(nominal, z)
            # The geometric radius misses the faint diffraction tails by up to ~1.5x off focus (more
            # near focus): start there, the probe is cheap next to the kernels.
            probe_box = (math.ceil(1.5 * radius / dy) + gap[0], math.ceil(1.5 * radius / dx) + gap[1])
            for _ in range(_MAX_GROWTHS + 3):
                probe, _ = compute(z, probe_classes, probe_box, probe=True)
                probe_support = _support(probe, support_threshold)
                if probe_support[0] + gap[0] <= probe_box[0] and probe_support[1] + gap[1] <= probe_box[1]:
                    break
                probe_box = (max(math.ceil(1.5 * probe_box[0]), probe_support[0] + gap[0] + 2),
                             max(math.ceil(1.5 * probe_box[1]), probe_support[1] + gap[1] + 2))
            # The other classes and the finer sampling reach at most a few pixels farther.
            box = tuple(s + max(PROBE_MARGIN_PX, math.ceil(PROBE_MARGIN_REL * s)) for s in probe_support)
            if square:
                box = (max(box), max(box))
            for attempt in range(_MAX_GROWTHS + 1):
                rep_patterns, rep_window = compute(z, reps, box)
                support = _support(rep_patterns, support_threshold)
                if support[0] < box[0] and support[1] < box[1]:
                    break
                if attempt == _MAX_GROWTHS:
                    warnings.warn(f"z = {z} µm: the support above the threshold still reaches the "
                                  f"simulated window; the kernel is cut there", stacklevel=2)
                    break
                box = (max(math.ceil(box[0] * 1.15), box[0] + gap[0]), max(math.ceil(box[1] * 1.15), box[1] + gap[1]))
            if square:
                support = (max(support), max(support))
            rep_patterns = _centre_crop(rep_patterns, support)
        window_sums.append(per_class(rep_window))
        kernel = _assemble(rep_patterns, orbits, grid.voxels)
        if clamp_relative is not None:
            keep = kernel.detach() >= clamp_relative * kernel.detach().amax()
            clamped_kernel = kernel * keep
            clamped.append((kernel - clamped_kernel).sum(dim=(-2, -1)))
            kernel = clamped_kernel
        else:
            clamped.append(torch.zeros_like(window_sums[-1]))
        kernels.append(kernel)
        supports.append(support)

    r_t = max(s[0] for s in supports)
    r_s = max(s[1] for s in supports)
    padded = [F.pad(k, (r_s - s[1], r_s - s[1], r_t - s[0], r_t - s[0])) for k, s in zip(kernels, supports)]
    H = torch.stack(padded, dim=0)
    window_sum = torch.stack(window_sums, dim=0)
    clamped_energy = torch.stack(clamped, dim=0)
    kernel_sum = H.sum(dim=(-2, -1))
    theory_f = float(theory.detach()) if isinstance(theory, torch.Tensor) else float(theory)
    return SimulatedPSF(
        H=H,
        depths_um=tuple(depths),
        supports=tuple((2 * s[0] + 1, 2 * s[1] + 1) for s in supports),
        collected_fraction=kernel_sum,
        collected_fraction_theory=theory_f,
        cropped_energy=(window_sum - kernel_sum - clamped_energy).detach(),
        truncated_energy=(theory_f - window_sum).detach(),
        clamped_energy=clamped_energy.detach(),
        pixel_um=(dy, dx),
        period=period,
        lenslet_centre_px=centre,
        oversampling=q,
        grid=optics.grid,
        computed_classes=len(reps),
        optics=optics,
        voxels_per_lenslet=grid.voxels,
    )


def _assemble(rep_patterns: torch.Tensor, orbits: dict[tuple[int, int], list[tuple[tuple[int, int], ClassOp]]],
              period: tuple[int, int]) -> torch.Tensor:
    """Fill ``(n_y, n_x, n_t, n_s)`` from the representatives' patterns through the symmetries."""
    n_y, n_x = period
    slots: list[torch.Tensor | None] = [None] * (n_y * n_x)
    for index, (rep, members) in enumerate(orbits.items()):
        for cls, op in members:
            slots[cls[0] * n_x + cls[1]] = apply_to_kernel(op, rep_patterns[index])
    return torch.stack(slots, dim=0).reshape(n_y, n_x, *rep_patterns.shape[-2:])  # type: ignore[arg-type]
