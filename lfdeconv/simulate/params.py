"""Optical parameters of a light-field microscope: a frozen, validated config record.

All lengths are in micrometres and say so in their names. The model is Broxton et al. 2013
(Optics Express 21:25418): a telecentric (4f) widefield microscope forms the native image plane
(NIP), a microlens array sits in the NIP, and the sensor sits ``microlens_distance_um`` behind it
(by default one microlens focal length). An optional relay images that plane onto the camera with
``relay_magnification``.

Geometry on the sensor (all in pixels of the *effective* sensor pitch
``pixel_um / relay_magnification``):

* square grid: the period is ``n = pitch / pixel`` pixels, which must be a whole number.
* hexagonal grid: lenslet rows run along x; the nearest-neighbour distance is the pitch; the
  period rectangle is ``n_y × n_x`` with ``n_x = pitch / pixel`` (a whole number) and
  ``n_y = round(√3·n_x)``. The image is taken as resampled along y so that this rectangle is whole
  pixels: the effective pixel height is ``√3·pitch / n_y`` (within a few per mille of the width
  for good pitches such as n_x = 8, 15, 26).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Mapping, Optional, Union

import yaml

from lfdeconv.config.schema import ConfigError, from_mapping

#: Relative tolerance for "a whole number of pixels per lenslet".
WHOLE_PIXEL_RTOL = 1e-6

CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs" / "optics"

#: Shipped presets: name -> YAML file under ``configs/optics``.
PRESETS: dict[str, str] = {
    "lfm_10x_na03": "lfm_10x_na03.yaml",
    "small": "small.yaml",
    "hex": "hex.yaml",
    "small_hex": "small_hex.yaml",
}


def lattice_period(grid: str, pixels_per_pitch: int) -> tuple[int, int]:
    """The period rectangle ``(n_y, n_x)`` of a lattice with ``pixels_per_pitch`` pixels per pitch along x.

    Square: ``(n, n)``. Hexagonal (rows along x): ``(round(√3·n), n)``, two rows of lenslets high.
    """
    n = int(pixels_per_pitch)
    if grid == "square":
        return (n, n)
    if grid == "hex":
        return (round(math.sqrt(3.0) * n), n)
    raise ValueError(f"grid: {grid!r} is not 'square' or 'hex'")


@dataclass(frozen=True)
class OpticsParams:
    """Optical parameters of a light-field microscope (lengths in µm).

    Parameters
    ----------
    magnification : objective + tube lens lateral magnification ``M`` (> 0).
    na : objective numerical aperture; must be below ``immersion_index``.
    wavelength_um : emission wavelength in vacuum.
    pitch_um : lenslet pitch (centre-to-centre distance of nearest neighbours).
    f_microlens_um : microlens focal length.
    pixel_um : camera pixel pitch.
    immersion_index : refractive index ``n`` of the immersion and sample medium.
    tube_lens_f_um : tube-lens focal length. In the telecentric model the intensity at the NIP
        does not depend on it (only ``M`` does); it sets ``f_objective_um = tube_lens_f_um / M``.
    relay_magnification : magnification from the microlens focal plane to the camera; the
        effective sensor pixel is ``pixel_um / relay_magnification``.
    microlens_distance_um : microlens-to-sensor distance; ``None`` means ``f_microlens_um``.
    grid : lenslet lattice, ``"square"`` or ``"hex"``.
    apodization : ``"aplanatic"`` (Abbe sine condition, the default) or ``"none"`` (uniform pupil).
    defocus_offset_um : axial offset added to every requested depth (object space); a
        calibration target.
    """

    magnification: float
    na: float
    wavelength_um: float
    pitch_um: float
    f_microlens_um: float
    pixel_um: float
    immersion_index: float = 1.0
    tube_lens_f_um: float = 200_000.0
    relay_magnification: float = 1.0
    microlens_distance_um: Optional[float] = None
    grid: Literal["square", "hex"] = "square"
    apodization: Literal["aplanatic", "none"] = "aplanatic"
    defocus_offset_um: float = 0.0

    def __post_init__(self) -> None:
        for name in ("magnification", "na", "wavelength_um", "pitch_um", "f_microlens_um",
                     "pixel_um", "immersion_index", "tube_lens_f_um", "relay_magnification"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"{name}: {value!r} must be a positive number")
        if self.microlens_distance_um is not None and not self.microlens_distance_um > 0:
            raise ConfigError(f"microlens_distance_um: {self.microlens_distance_um!r} must be positive")
        if not math.isfinite(self.defocus_offset_um):
            raise ConfigError(f"defocus_offset_um: {self.defocus_offset_um!r} must be finite")
        if self.immersion_index < 1.0:
            raise ConfigError(f"immersion_index: {self.immersion_index} must be at least 1")
        if self.na >= self.immersion_index:
            raise ConfigError(
                f"na: {self.na} must be below the immersion index n={self.immersion_index}"
            )
        if self.grid not in ("square", "hex"):
            raise ConfigError(f"grid: {self.grid!r} is not allowed; choose 'square' or 'hex'")
        if self.apodization not in ("aplanatic", "none"):
            raise ConfigError(f"apodization: {self.apodization!r} is not allowed; choose 'aplanatic' or 'none'")
        ratio = self.pitch_um / self.sensor_pixel_um
        n = round(ratio)
        if abs(ratio - n) > WHOLE_PIXEL_RTOL * ratio or n < 2:
            lo, hi = max(2, math.floor(ratio)), max(2, math.ceil(ratio))
            suggestion = " or ".join(
                f"pitch_um={k * self.sensor_pixel_um:.6g} ({k} px)" for k in sorted({lo, hi})
            )
            kind = "a square" if self.grid == "square" else "a hexagonal"
            raise ConfigError(
                f"pitch_um: {self.pitch_um} is {ratio:.4g} pixels of {self.sensor_pixel_um:.6g} µm "
                f"(pixel_um={self.pixel_um} / relay_magnification={self.relay_magnification}); "
                f"{kind} lenslet grid needs a whole number (≥ 2) of pixels per lenslet pitch, "
                f"e.g. {suggestion}"
            )

    # ----------------------------------------------------------------- derived quantities
    @property
    def sensor_pixel_um(self) -> float:
        """Effective pixel pitch in the microlens focal plane, ``pixel_um / relay_magnification``."""
        return self.pixel_um / self.relay_magnification

    @property
    def sensor_distance_um(self) -> float:
        """Microlens-to-sensor distance actually used (µm)."""
        return self.f_microlens_um if self.microlens_distance_um is None else self.microlens_distance_um

    @property
    def f_objective_um(self) -> float:
        """Objective focal length ``tube_lens_f_um / magnification`` (µm)."""
        return self.tube_lens_f_um / self.magnification

    @property
    def half_angle_rad(self) -> float:
        """Object-space aperture half-angle ``α = asin(na / n)``."""
        return math.asin(self.na / self.immersion_index)

    @property
    def collected_fraction_theory(self) -> float:
        """Fraction of an isotropic emitter's light inside the aperture cone, ``(1 − cos α) / 2``."""
        return (1.0 - math.cos(self.half_angle_rad)) / 2.0

    @property
    def period(self) -> tuple[int, int]:
        """Lenslet period in pixels ``(n_y, n_x)`` (see the module docstring for the hex rectangle)."""
        return lattice_period(self.grid, round(self.pitch_um / self.sensor_pixel_um))

    @property
    def pixel_size_um(self) -> tuple[float, float]:
        """Effective pixel size ``(dy, dx)`` in µm at the microlens focal plane.

        Equal for a square grid; for a hexagonal grid ``dy = √3·pitch / n_y`` (resampled rows).
        """
        n_y, n_x = self.period
        dx = self.pitch_um / n_x
        dy = dx if self.grid == "square" else math.sqrt(3.0) * self.pitch_um / n_y
        return (dy, dx)

    @property
    def hex_resampling(self) -> float:
        """Row resampling factor ``dy / dx`` (1 for a square grid)."""
        dy, dx = self.pixel_size_um
        return dy / dx

    @property
    def lenslet_axis_px(self) -> tuple[float, float]:
        """Position of the origin lenslet's axis in the period cell, in pixels: ``((n_y − 1)/2, (n_x − 1)/2)``.

        The lattice starts at pixel 0 (docs/theory.md#layout): the origin lenslet's cell spans pixels
        ``0 … n − 1`` along each axis, so its axis is the centre of that cell. That is the centre of
        pixel ``n // 2`` for an odd period and the edge between pixels ``n/2 − 1`` and ``n/2`` for an
        even one. On a hexagonal grid the second lenslet of the rectangle sits at
        ``(n_y − 1/2, n_x − 1/2)`` modulo the period: the rectangle's corners.
        """
        n_y, n_x = self.period
        return ((n_y - 1) / 2.0, (n_x - 1) / 2.0)

    @property
    def lenslet_centre_px(self) -> tuple[int, int]:
        """The pixel (voxel class) nearest the origin lenslet's axis: ``(n_y // 2, n_x // 2)``.

        Exactly on the axis (:attr:`lenslet_axis_px`) for odd periods; half a pixel past it along
        an axis whose period is even.
        """
        n_y, n_x = self.period
        return (n_y // 2, n_x // 2)

    @property
    def voxel_pitch_um(self) -> tuple[float, float]:
        """Lateral voxel spacing in object space ``(dy, dx) / magnification`` (µm)."""
        dy, dx = self.pixel_size_um
        return (dy / self.magnification, dx / self.magnification)

    def replace(self, **changes: Any) -> "OpticsParams":
        """A copy with ``changes`` applied (validated again)."""
        return dataclasses.replace(self, **changes)


def optics_mapping(source: Union[str, Path, Mapping[str, Any]]) -> dict[str, Any]:
    """The raw, unvalidated mapping of optical parameters in a preset, a YAML file or a mapping.

    A YAML file or mapping may hold the keys at the top level or under an ``optics:`` section.
    """
    if isinstance(source, Mapping):
        mapping = source.get("optics", source) if set(source) == {"optics"} else source
        return dict(mapping)
    text = str(source)
    path = CONFIG_DIR / PRESETS[text] if text in PRESETS else Path(text)
    if not path.is_file():
        raise ConfigError(f"optics: no preset or file named {text!r}; presets are {sorted(PRESETS)}")
    with open(path, encoding="utf-8") as handle:
        mapping = yaml.safe_load(handle) or {}
    if not isinstance(mapping, Mapping):
        raise ConfigError(f"optics: {path} must hold a mapping, got {type(mapping).__name__}")
    if set(mapping) == {"optics"}:
        mapping = mapping["optics"]
    return dict(mapping)


def load_optics(source: Union[str, Path, Mapping[str, Any], OpticsParams]) -> OpticsParams:
    """Load and validate optical parameters.

    Parameters
    ----------
    source : a preset name from :data:`PRESETS`, a path to a YAML file, a mapping, or an
        :class:`OpticsParams` (returned unchanged). A YAML file may hold the keys at the top level
        or under an ``optics:`` section.

    Raises
    ------
    ConfigError : unknown keys, wrong types or inconsistent optics; the message names the key.
    """
    if isinstance(source, OpticsParams):
        return source
    return from_mapping(OpticsParams, optics_mapping(source), where="optics")
