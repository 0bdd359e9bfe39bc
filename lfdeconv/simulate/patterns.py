"""The per-class physics of the PSF simulation: one depth's sensor patterns for a list of voxel classes.

Per class: the NIP field of the point source (:mod:`.debye`), times the microlens array's phase
placed for the class (:mod:`.microlens`), propagated to the sensor (:mod:`.propagate`) and
integrated over each pixel. :func:`class_patterns` is the entry point; :class:`Physics` holds the
optical parameters (floats, or tensors for gradients).
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import torch

from lfdeconv.simulate.debye import native_image_field
from lfdeconv.simulate.microlens import (
    microlens_transmittance,
    nearest_offset,
    square_microlens_factors,
)
from lfdeconv.simulate.params import OpticsParams
from lfdeconv.simulate.propagate import pixel_intensity, transfer_function
from lfdeconv.simulate.sampling import WindowAxis

__all__ = ["DIFFERENTIABLE_PARAMETERS", "FACTORIZE_SQUARE", "Physics", "class_patterns", "nip_field"]

#: Parameters that may be replaced by tensors (for gradients) in :func:`simulate_psf`.
DIFFERENTIABLE_PARAMETERS = (
    "magnification", "na", "wavelength_um", "immersion_index", "pitch_um", "f_microlens_um",
    "microlens_distance_um", "defocus_offset_um",
)


class Physics:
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



def nip_field(physics: "Physics", optics: OpticsParams, depth_um: float, axes: tuple[WindowAxis, WindowAxis],
              offset_px: tuple[float, float], dtype: torch.dtype, device: Any,
              bessel_cache: dict | None = None) -> torch.Tensor:
    """NIP field ``(N_y, N_x)`` of the point ``offset_px`` from the voxel pixel's centre
    (``bessel_cache``: see :func:`lfdeconv.simulate.debye.bessel_matrices`)."""
    dy, dx = optics.pixel_size_um
    y_sym = axes[0].symmetric_positions(dy, dtype, device) - offset_px[0] * dy
    x_sym = axes[1].symmetric_positions(dx, dtype, device) - offset_px[1] * dx
    z = torch.as_tensor([depth_um], dtype=dtype, device=device) + physics.defocus_offset_um
    nip = native_image_field(
        y_sym, x_sym, z, na=physics.na, magnification=physics.magnification,
        wavelength_um=physics.wavelength_um, immersion_index=physics.immersion_index,
        apodization=optics.apodization, bessel_cache=bessel_cache)[0]
    (ay, ax) = axes
    return nip[ay.hi - ay.lo:ay.hi - ay.lo + ay.n, ax.hi - ax.lo:ax.hi - ax.lo + ax.n]


def class_patterns(
    physics: "Physics",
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
    integration's end correction) are integrated. ``transfer_cache`` (a dict, one per simulation)
    keeps what later calls reuse: the transfer functions and the NIP table's Bessel matrices.

    Returns
    -------
    patterns : (len(classes), 2·box_t+1, 2·box_s+1) real tensor, power per pixel, centred on each
        voxel's pixel.
    window_power : (len(classes),) power on the whole propagation window (detached; Parseval).
    """
    dy, dx = optics.pixel_size_um
    axes = (WindowAxis.make(box[0], guard[0], q), WindowAxis.make(box[1], guard[1], q))
    n_y_s, n_x_s = axes[0].n, axes[1].n
    y_rel = axes[0].positions(dy, dtype, device)
    x_rel = axes[1].positions(dx, dtype, device)
    nip = nip_field(physics, optics, depth_um, axes, offset_px, dtype, device, transfer_cache.setdefault("bessel", {}))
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
    if optics.grid == "square" and FACTORIZE_SQUARE:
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
FACTORIZE_SQUARE = True


def _square_class_patterns(physics: "Physics", nip: torch.Tensor, classes: Sequence[tuple[int, int]],
                           y_rel: torch.Tensor, x_rel: torch.Tensor, dy: float, dx: float,
                           origin: tuple[float, float], transfer: torch.Tensor, transfer_t: torch.Tensor,
                           axes: tuple[WindowAxis, WindowAxis], box: tuple[int, int], area: float, chunk: int,
                           need_power: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
    """:func:`class_patterns` for a square grid, whose transmittance is ``t_a(y)·t_b(x)``.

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
