"""The lenslet lattice of a raw camera frame: calibration from a white image, and rectification.

A real light-field camera frame has lenslets that span a non-integer number of pixels, at a
small angle and an arbitrary offset. :func:`find_lattice` measures that lattice from a white
(radiometry) image; :func:`rectify` resamples a frame onto the project's grid (SPEC §1): axis
aligned, exactly ``N`` pixels per lenslet period, the lattice starting at index 0, and each
lenslet's axis at ``(N − 1)/2`` in its period, where :mod:`lfdeconv.simulate` puts it.

Lattice model (pixels of the raw frame, ``(y, x)``, measured from the centre of pixel (0, 0)):
lenslet ``(i, j)`` is centred at ``origin + i·a₁ + j·a₂``.

* square grid: ``a₁`` runs along a row (≈ +x), ``a₂`` along a column (≈ +y);
* hexagonal grid with rows along x (the project's convention): ``a₁`` ≈ ``p·(0, 1)`` and
  ``a₂`` ≈ ``p·(√3/2, 1/2)``, the next row half a pitch further along x;
* hexagonal grid with rows along y: ``a₁`` ≈ ``p·(1, 0)``, ``a₂`` ≈ ``p·(1/2, √3/2)``. Such a
  frame rectifies with its axes swapped (output x follows the rows), so that the output is the
  project's rows-along-x period.

Calibration (:func:`find_lattice`): the Fourier peaks of the white image give the reciprocal
lattice and, through their phases, the offset; the intensity-weighted centroid of every lenslet
(a smooth window on each predicted centre, after dividing out a smooth vignetting envelope fitted
to the lenslet intensities) then feeds a least-squares affine fit of the whole lattice. A window
pulls its centroid towards its own centre; that pull is measured by moving the windows and taken
out, so each pass lands on the centres of symmetry of the lenslet images. Dim (dead, vignetted)
lenslets and outliers of the fit are rejected. It assumes each lenslet's image is symmetric and
brightest towards its middle, as a white image of a light-field microscope is.

Rectification (:func:`rectify`) is one affine resampling per frame
(:func:`scipy.ndimage.affine_transform`, spline order :data:`DEFAULT_ORDER`); the values are
intensities per raw pixel, resampled, not re-integrated over the rectified pixel.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence, Union

import numpy as np
import scipy.fft
import scipy.linalg
import yaml
from scipy import ndimage
from scipy.signal import windows

from lfdeconv.simulate.params import lattice_period

__all__ = [
    "DEFAULT_ORDER",
    "LensletLattice",
    "Rectification",
    "find_lattice",
    "plan_rectification",
    "rectified_flat",
    "rectify",
    "render_white_image",
]

#: Spline order of :func:`rectify`. Measured by ``scripts/bench_lattice.py``: rectifying a
#: rotated 15.38-px rendering to N = 15 is off by 1e-4 RMS (5e-4 max) of the peak for a white
#: image and 8e-4 (1.4e-2) for sharp σ = 1.2 px spots (order 1: 7e-3 and 1.1e-2 RMS); RL on a
#: frame rectified from a 7.7-px raw frame loses 0.02–0.04 dB PSNR to the ideal rectified frame
#: with order 3 (order 5: the same; order 1: 0.5–0.6 dB; order 0: 1.3–1.5 dB).
DEFAULT_ORDER = 3

#: Smallest lenslet pitch (px) whose centroids can be measured.
MIN_PITCH_PX = 4.0

#: A visible lattice's strongest Fourier peak stands this far above the lower quartile of the
#: spectrum on the ring of its frequency.
MIN_PEAK_CONTRAST = 300.0

#: Rectified white-image values below this fraction of its 99th percentile are unlit (gain 0).
FLAT_FLOOR = 0.05

_SQRT3 = math.sqrt(3.0)
_CHUNK_ROWS = 256
_WINDOW = 0.95      # centroid window radius / inradius of the lattice cell
_WINDOW_FLAT = 0.5  # the window is 1 out to this fraction of its radius, then falls as cos²
_PROBE_PX = 0.25    # window step that measures the centroid's pull
_PULL_REGION_LENSLETS = 30  # the pull is measured on the central 30 × 30 lenslets
_USABLE = 0.8       # lenslets dimmer than this (relative to the vignetting envelope) are rejected
ArrayLike = Union[np.ndarray, float, None]


# ----------------------------------------------------------------------------- the record
@dataclass(frozen=True)
class LensletLattice:
    """A lenslet lattice in the pixels of a raw frame (see the module docstring for the model).

    Attributes
    ----------
    grid : ``"square"`` or ``"hex"``.
    origin_px : ``(y, x)`` centre of the reference lenslet ``(0, 0)``, px.
    vectors_px : the basis ``(a₁, a₂)``, each ``(dy, dx)`` in px.
    residual_px : RMS distance of the measured centroids from the fitted lattice (px).
    n_lenslets : lenslets used in the fit.
    n_rejected : lenslets measured but rejected (dim, dead or outliers).
    rows_along : ``"x"`` or ``"y"``: the axis along which ``a₁`` (a row of lenslets) runs.
        Always ``"x"`` for a square grid.
    """

    grid: str
    origin_px: tuple[float, float]
    vectors_px: tuple[tuple[float, float], tuple[float, float]]
    residual_px: float = 0.0
    n_lenslets: int = 0
    n_rejected: int = 0
    rows_along: str = "x"

    def __post_init__(self) -> None:
        if self.grid not in ("square", "hex"):
            raise ValueError(f"grid: {self.grid!r} is not 'square' or 'hex'")
        if self.rows_along not in ("x", "y") or (self.grid == "square" and self.rows_along != "x"):
            raise ValueError(f"rows_along: {self.rows_along!r} must be 'x' (or 'y' for a hex grid)")
        origin = tuple(float(v) for v in self.origin_px)
        vectors = tuple(tuple(float(v) for v in vec) for vec in self.vectors_px)
        if len(origin) != 2 or len(vectors) != 2 or any(len(v) != 2 for v in vectors):
            raise ValueError(f"origin_px must be (y, x) and vectors_px two (dy, dx) pairs; "
                             f"got {self.origin_px!r}, {self.vectors_px!r}")
        if not all(math.isfinite(v) for v in origin + vectors[0] + vectors[1]):
            raise ValueError(f"lattice values must be finite; got origin {origin}, vectors {vectors}")
        det = vectors[0][0] * vectors[1][1] - vectors[0][1] * vectors[1][0]
        if not abs(det) > 1e-6 * (math.hypot(*vectors[0]) * math.hypot(*vectors[1])):
            raise ValueError(f"vectors_px {vectors} are parallel: not a lattice")
        object.__setattr__(self, "origin_px", origin)
        object.__setattr__(self, "vectors_px", vectors)
        object.__setattr__(self, "residual_px", float(self.residual_px))
        object.__setattr__(self, "n_lenslets", int(self.n_lenslets))
        object.__setattr__(self, "n_rejected", int(self.n_rejected))

    @classmethod
    def regular(cls, grid: str, pitch_px: float, angle_deg: float, origin_px: tuple[float, float],
                rows_along: str = "x") -> "LensletLattice":
        """The ideal lattice of one pitch (px), rotated by ``angle_deg`` (as :attr:`angle_deg`)."""
        th = math.radians(angle_deg)

        def rot(dy: float, dx: float) -> tuple[float, float]:
            return (dy * math.cos(th) + dx * math.sin(th), dx * math.cos(th) - dy * math.sin(th))

        p = float(pitch_px)
        if grid == "square":
            vectors = (rot(0.0, p), rot(p, 0.0))
        elif rows_along == "x":
            vectors = (rot(0.0, p), rot(p * _SQRT3 / 2, p / 2))
        else:
            vectors = (rot(p, 0.0), rot(p / 2, p * _SQRT3 / 2))
        return cls(grid, origin_px, vectors, rows_along=rows_along)

    def distance_to(self, other: "LensletLattice", shape: Sequence[int]) -> np.ndarray:
        """(K,) distance (px) from each of ``other``'s lenslet centres in ``shape`` to this lattice's nearest centre."""
        theirs = other.centers(shape)
        nearest = np.rint((theirs - np.asarray(self.origin_px)) @ np.linalg.inv(self.basis).T)
        return np.hypot(*(self._positions(nearest) - theirs).T)

    # ------------------------------------------------------------------ derived geometry
    @property
    def basis(self) -> np.ndarray:
        """(2, 2) matrix whose columns are ``a₁`` and ``a₂`` (``(dy, dx)`` rows)."""
        return np.array(self.vectors_px, dtype=np.float64).T

    @property
    def pitch_px(self) -> tuple[float, float]:
        """Lengths ``(|a₁|, |a₂|)`` of the two basis vectors, px (along a row, then across)."""
        return (math.hypot(*self.vectors_px[0]), math.hypot(*self.vectors_px[1]))

    @property
    def angle_deg(self) -> float:
        """Rotation of ``a₁`` from its nominal axis (x, or y when ``rows_along == "y"``), degrees.

        Positive turns +x towards +y (clockwise on screen, y down).
        """
        dy, dx = self.vectors_px[0]
        if self.rows_along == "x":
            return math.degrees(math.atan2(dy, dx))
        return math.degrees(math.atan2(-dx, dy))

    def indices(self, shape: Sequence[int]) -> np.ndarray:
        """(K, 2) integer lattice indices ``(i, j)`` of the lenslets centred inside ``shape``."""
        return _sites_inside(np.asarray(self.origin_px), self.basis, shape, margin=-0.5)

    def centers(self, shape: Sequence[int]) -> np.ndarray:
        """(K, 2) ``(y, x)`` centres (px) of every lenslet centred inside an image of ``shape``.

        Rows of the result follow :meth:`indices`.
        """
        return self._positions(self.indices(shape))

    def _positions(self, idx: np.ndarray) -> np.ndarray:
        return np.asarray(self.origin_px) + np.asarray(idx, dtype=np.float64) @ self.basis.T

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        """Plain, YAML-safe dict (floats, ints, strings, lists); :meth:`from_dict` reverses it."""
        return {
            "grid": self.grid,
            "rows_along": self.rows_along,
            "origin_px": list(self.origin_px),
            "vectors_px": [list(v) for v in self.vectors_px],
            "residual_px": self.residual_px,
            "n_lenslets": self.n_lenslets,
            "n_rejected": self.n_rejected,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "LensletLattice":
        """Inverse of :meth:`to_dict`; unknown keys are an error (derived ``pitch_px``/``angle_deg`` are ignored)."""
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - fields - {"pitch_px", "angle_deg"}
        if unknown:
            raise ValueError(f"lenslet lattice: unknown keys {sorted(unknown)}; expected {sorted(fields)}")
        missing = {"grid", "origin_px", "vectors_px"} - set(d)
        if missing:
            raise ValueError(f"lenslet lattice: missing keys {sorted(missing)}")
        try:
            return cls(**{k: v for k, v in d.items() if k in fields})
        except (TypeError, ValueError) as exc:  # e.g. origin_px: 5, residual_px: abc
            raise ValueError(f"lenslet lattice: {exc}; expected origin_px: [y, x], vectors_px: [[dy, dx], [dy, dx]] "
                             "in pixels and plain numbers elsewhere") from None

    def to_yaml(self, path: Union[str, Path], overwrite: bool = False) -> None:
        """Write the lattice as YAML (floats by ``repr``, so :meth:`from_yaml` gives it back exactly).

        The file is written atomically and an existing one is kept unless ``overwrite``.
        """
        from lfdeconv.io import write_text

        d = self.to_dict()
        d["pitch_px"] = list(self.pitch_px)  # for the reader; ignored when loading
        d["angle_deg"] = self.angle_deg
        write_text(path, yaml.safe_dump(d, sort_keys=False), overwrite=overwrite)

    @classmethod
    def from_yaml(cls, path: Union[str, Path]) -> "LensletLattice":
        """Read a lattice written by :meth:`to_yaml`; a malformed file is a ``ValueError`` naming it."""
        try:
            d = yaml.safe_load(Path(path).read_text())
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            where = f"{path}:{mark.line + 1}" if mark is not None else str(path)
            raise ValueError(f"{where}: not valid YAML ({getattr(exc, 'problem', None) or exc})") from None
        if not isinstance(d, Mapping):
            raise ValueError(f"{path}: not a lenslet lattice (expected a mapping, got {type(d).__name__})")
        try:
            return cls.from_dict(d)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None


def _sites_inside(origin: np.ndarray, basis: np.ndarray, shape: Sequence[int], margin: float) -> np.ndarray:
    """(K, 2) indices of the lattice sites at least ``margin`` px inside the pixel centres' box of ``shape``.

    ``margin = −0.5`` keeps every site over a pixel of the frame.
    """
    h, w = int(shape[0]), int(shape[1])
    corners = np.array([[0.0, 0.0], [0.0, w - 1.0], [h - 1.0, 0.0], [h - 1.0, w - 1.0]])
    st = (corners - origin) @ np.linalg.inv(basis).T
    lo, hi = np.floor(st.min(axis=0)) - 1, np.ceil(st.max(axis=0)) + 1
    jj, ii = np.meshgrid(np.arange(lo[1], hi[1] + 1), np.arange(lo[0], hi[0] + 1), indexing="ij")
    idx = np.stack([ii.ravel(), jj.ravel()], axis=1).astype(np.int64)
    c = origin + idx @ basis.T
    if margin < 0:  # half-open pixel box: a centre on the far edge belongs to no pixel
        inside = (c[:, 0] >= margin) & (c[:, 0] < h - 1 - margin) & (c[:, 1] >= margin) & (c[:, 1] < w - 1 - margin)
    else:
        inside = (c[:, 0] >= margin) & (c[:, 0] <= h - 1 - margin) & (c[:, 1] >= margin) & (c[:, 1] <= w - 1 - margin)
    return idx[inside]


# ----------------------------------------------------------------------------- input checks
def _as_image(image: Any, name: str) -> np.ndarray:
    arr = np.asarray(image)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a 2-D (y, x) image; got shape {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.number) and not np.iscomplexobj(arr)):
        raise ValueError(f"{name} must be real numbers; got dtype {arr.dtype}")
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} has {int((~np.isfinite(arr)).sum())} non-finite pixels")
    return arr


def _subtract_dark(image: np.ndarray, dark: ArrayLike, name: str) -> np.ndarray:
    if dark is None:
        return image
    d = np.asarray(dark, dtype=np.float64)
    if d.ndim == 0:
        return image - float(d)
    if d.shape != image.shape[-2:]:
        raise ValueError(f"dark: shape {d.shape} does not match the {name}'s frame {image.shape[-2:]}; "
                         "give a scalar or an image of the same (y, x) size")
    if not np.all(np.isfinite(d)):
        raise ValueError("dark has non-finite pixels")
    return image - d


# ----------------------------------------------------------------------------- Fourier estimate
def _fourier_estimate(img: np.ndarray) -> np.ndarray:
    """Reciprocal basis (2, 2) rows ``k₁, k₂`` (cycles/px, ``(ky, kx)``) of the strongest lattice."""
    h, w = img.shape
    win_y, win_x = windows.hann(h, sym=False), windows.hann(w, sym=False)
    f = ((img - img.mean()) * win_y[:, None] * win_x[None, :]).astype(np.float32)
    spec = np.abs(scipy.fft.fft2(f)) ** 2  # the full plane: no half-plane edge to find false peaks on
    del f
    ky = scipy.fft.fftfreq(h)[:, None]
    kx = scipy.fft.fftfreq(w)[None, :]
    sigma = min(h, w) / 12.0  # high-pass: suppress a vignetting envelope, keep periods < image/3
    spec *= ((1.0 - np.exp(-2.0 * math.pi ** 2 * sigma ** 2 * (ky ** 2 + kx ** 2))) ** 2).astype(np.float32)
    spec[np.ix_([-1, 0, 1], [-1, 0, 1])] = 0.0  # DC and its nearest bins
    peak = float(spec.max())
    iy, ix = np.unravel_index(int(np.argmax(spec)), spec.shape)
    r_star = math.hypot(ky[iy, 0], kx[0, ix])
    # A lattice concentrates its power in a few peaks; a random texture spreads it over the ring.
    radius = np.sqrt(ky ** 2 + kx ** 2)
    ring = (np.abs(radius - r_star) <= max(0.1 * r_star, 3.0 / min(h, w))) & (spec > 0)
    floor = float(np.percentile(spec[ring], 25))
    if not peak > MIN_PEAK_CONTRAST * max(floor, np.finfo(float).tiny):
        raise ValueError(
            f"no lenslet lattice visible: the strongest Fourier peak of the white image (period "
            f"{1.0 / max(r_star, 1e-12):.3g} px) is only {peak / max(floor, np.finfo(float).tiny):.3g}× the lower "
            f"quartile of the spectrum at its frequency (a lattice gives > {MIN_PEAK_CONTRAST:g}×); "
            "is this a white (radiometry) image of the lenslet array?")
    size = (max(3, int(r_star * h / 2) | 1), max(3, int(r_star * w / 2) | 1))
    local = ndimage.maximum_filter(spec, size=size, mode="wrap")
    cand = np.argwhere((spec == local) & (spec >= 0.05 * peak))
    kvec = np.stack([ky[cand[:, 0], 0], kx[0, cand[:, 1]]], axis=1)
    order = np.argsort(np.hypot(kvec[:, 0], kvec[:, 1]), kind="stable")
    cand, kvec = cand[order], kvec[order]
    first = 0
    second = None
    n1 = np.hypot(*kvec[first])
    for m in range(1, len(kvec)):
        sin = abs(kvec[first, 0] * kvec[m, 1] - kvec[first, 1] * kvec[m, 0]) / (n1 * np.hypot(*kvec[m]))
        if sin > 0.5:
            second = m
            break
    if second is None:
        raise ValueError("no two-dimensional lenslet lattice visible: the white image's Fourier peaks "
                         "lie on one line (stripes?)")
    k = np.stack([_refine_peak(spec, cand[first], h, w), _refine_peak(spec, cand[second], h, w)])
    return k


def _refine_peak(spec: np.ndarray, at: np.ndarray, h: int, w: int) -> np.ndarray:
    """Sub-bin peak position (cycles/px) by parabolic fits of the log spectrum along each axis."""
    iy, ix = int(at[0]), int(at[1])

    def offset(lo: float, mid: float, hi: float) -> float:
        lo, mid, hi = (math.log(max(v, 1e-300)) for v in (lo, mid, hi))
        den = lo - 2 * mid + hi
        return 0.0 if den >= 0 else float(np.clip(0.5 * (lo - hi) / den, -0.5, 0.5))

    dy = offset(spec[(iy - 1) % h, ix], spec[iy, ix], spec[(iy + 1) % h, ix])
    dx = offset(spec[iy, (ix - 1) % w], spec[iy, ix], spec[iy, (ix + 1) % w])
    return np.array([((iy + h // 2) % h - h // 2 + dy) / h, ((ix + w // 2) % w - w // 2 + dx) / w])


def _choose_basis(real: np.ndarray, grid: str) -> tuple[np.ndarray, str]:
    """Pick ``(a₁, a₂)`` (columns) by the conventions of the module docstring from any basis."""
    a, b = real[:, 0], real[:, 1]
    cands = [a, b, a + b, a - b]
    cands = cands + [-c for c in cands]
    lengths = np.array([np.hypot(*c) for c in cands])
    short = [cands[i] for i in np.argsort(lengths, kind="stable")[: (4 if grid == "square" else 6)]]

    def closest(direction: tuple[float, float]) -> np.ndarray:
        d = np.asarray(direction)
        return max(short, key=lambda c: float(c @ d) / np.hypot(*c))

    if grid == "square":
        return np.stack([closest((0.0, 1.0)), closest((1.0, 0.0))], axis=1), "x"
    along_x = closest((0.0, 1.0))
    if abs(along_x[0]) <= abs(along_x[1]) * math.tan(math.radians(15.0)):
        return np.stack([along_x, closest((_SQRT3 / 2, 0.5))], axis=1), "x"
    return np.stack([closest((1.0, 0.0)), closest((0.5, _SQRT3 / 2))], axis=1), "y"


def _check_grid(basis: np.ndarray, grid: str) -> None:
    a, b = basis[:, 0], basis[:, 1]
    ratio = np.hypot(*b) / np.hypot(*a)
    cos = abs(float(a @ b)) / (np.hypot(*a) * np.hypot(*b))
    angle = math.degrees(math.acos(min(1.0, cos)))
    want = 90.0 if grid == "square" else 60.0
    if abs(angle - want) > 8.0 or not 0.85 < ratio < 1.18:
        other = "hex" if grid == "square" else "square"
        raise ValueError(
            f"the white image's lattice does not look {grid}: its nearest lenslets are "
            f"{angle:.1f}° apart (a {grid} grid has {want:g}°) with pitches "
            f"{np.hypot(*a):.3g} and {np.hypot(*b):.3g} px; try grid={other!r}")


def _phase_origin(img: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """Lattice site nearest the image centre, from the phases of the two fundamental Fourier components."""
    h, w = img.shape
    centre = np.array([(h - 1) / 2.0, (w - 1) / 2.0])
    k = np.linalg.inv(basis)  # rows: k₁, k₂ with k_i · a_j = δ_ij
    f = (img - img.mean()) * windows.hann(h, sym=False)[:, None] * windows.hann(w, sym=False)[None, :]
    y = np.arange(h) - centre[0]
    x = np.arange(w) - centre[1]
    frac = []
    for kk in k:
        u = np.exp(-2j * math.pi * kk[0] * y)
        v = np.exp(-2j * math.pi * kk[1] * x)
        frac.append(-np.angle(u @ f @ v) / (2 * math.pi))
    return centre + basis @ np.array(frac)


# ----------------------------------------------------------------------------- centroids and fit
def _site_fields(lat_origin: np.ndarray, basis: np.ndarray, rows: slice, w: int):
    """Nearest-site index (by rounding lattice coordinates) and distance (px) for rows ``rows``."""
    inv = np.linalg.inv(basis)
    y = np.arange(rows.start, rows.stop, dtype=np.float64)[:, None] - lat_origin[0]
    x = np.arange(w, dtype=np.float64)[None, :] - lat_origin[1]
    s = inv[0, 0] * y + inv[0, 1] * x
    t = inv[1, 0] * y + inv[1, 1] * x
    i, j = np.rint(s), np.rint(t)
    ds, dt = s - i, t - j
    dy = basis[0, 0] * ds + basis[0, 1] * dt
    dx = basis[1, 0] * ds + basis[1, 1] * dt
    return i.astype(np.int64), j.astype(np.int64), np.hypot(dy, dx)


def _inradius(basis: np.ndarray) -> float:
    area = abs(np.linalg.det(basis))
    return 0.5 * area / max(np.hypot(*basis[:, 0]), np.hypot(*basis[:, 1]))


def _poly_terms(c: np.ndarray, shape: tuple[int, int], degree: int = 4) -> np.ndarray:
    u = 2.0 * c[..., 0] / max(shape[0] - 1, 1) - 1.0
    v = 2.0 * c[..., 1] / max(shape[1] - 1, 1) - 1.0
    return np.stack([u ** p * v ** (d - p) for d in range(degree + 1) for p in range(d + 1)], axis=-1)


def _measure(img: np.ndarray, origin: np.ndarray, basis: np.ndarray, radius: float):
    """Windowed centroid and windowed sum of every lenslet whose window lies inside the frame.

    The window around each predicted centre is 1 out to ``_WINDOW_FLAT·r``, then falls as cos²
    to 0 at ``r``. Returns lattice indices (K, 2), centroids (K, 2) px and windowed sums (K,).
    """
    h, w = img.shape
    idx = _sites_inside(origin, basis, (h, w), margin=radius + 1.0)
    if len(idx) == 0:
        return idx, np.zeros((0, 2)), np.zeros(0)
    i0, j0 = idx.min(axis=0)
    label_of = np.zeros((int(idx[:, 0].max() - i0 + 1), int(idx[:, 1].max() - j0 + 1)), dtype=np.int32)
    label_of[idx[:, 0] - i0, idx[:, 1] - j0] = np.arange(1, len(idx) + 1)
    labels = np.zeros((h, w), dtype=np.int32)
    weighted = np.zeros((h, w), dtype=np.float64)
    for r0 in range(0, h, _CHUNK_ROWS):
        rows = slice(r0, min(h, r0 + _CHUNK_ROWS))
        i, j, d = _site_fields(origin, basis, rows, w)
        i -= i0
        j -= j0
        ok = (d < radius) & (i >= 0) & (i < label_of.shape[0]) & (j >= 0) & (j < label_of.shape[1])
        labels[rows][ok] = label_of[i[ok], j[ok]]
        taper = np.clip((d / radius - _WINDOW_FLAT) / (1.0 - _WINDOW_FLAT), 0.0, 1.0)
        weighted[rows] = img[rows] * np.cos(0.5 * math.pi * taper) ** 2
    ids = np.arange(1, len(idx) + 1)
    sums = np.asarray(ndimage.sum_labels(weighted, labels, ids), dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):  # an unlit window has no centroid: NaN, rejected later
        cm = np.array(ndimage.center_of_mass(weighted, labels, ids), dtype=np.float64).reshape(-1, 2)
    return idx, cm, sums


def _envelope_image(coef: np.ndarray, shape: tuple[int, int], degree: int = 4) -> np.ndarray:
    """The fitted vignetting envelope at every pixel, floored at 5 % of its maximum.

    The polynomial of :func:`_poly_terms` is separable term by term: ``U · C · Vᵀ``.
    """
    h, w = shape
    u = 2.0 * np.arange(h) / max(h - 1, 1) - 1.0
    v = 2.0 * np.arange(w) / max(w - 1, 1) - 1.0
    powers_u = u[:, None] ** np.arange(degree + 1)
    powers_v = v[:, None] ** np.arange(degree + 1)
    c = np.zeros((degree + 1, degree + 1))
    k = 0
    for d in range(degree + 1):
        for p in range(d + 1):
            c[p, d - p] = coef[k]
            k += 1
    env = powers_u @ c @ powers_v.T
    return np.maximum(env, 0.05 * env.max())


def _fit_envelope(centres: np.ndarray, sums: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Coefficients of a degree-4 polynomial (:func:`_poly_terms`) through the lit lenslets' intensities.

    Lenslets under :data:`_USABLE` of the fitted surface (dead, or clipped by a field stop) are
    left out, iteratively, so that they neither bend the surface nor enter the lattice fit.
    """
    lit = sums > 0.2 * np.percentile(sums, 90)
    a = _poly_terms(centres, shape)
    coef = np.zeros(a.shape[1])
    for _ in range(5):
        if lit.sum() < a.shape[1] * 2:
            coef = np.zeros(a.shape[1])
            coef[0] = float(np.median(sums[lit])) if lit.any() else 1.0
            break
        coef = scipy.linalg.lstsq(a[lit], sums[lit])[0]
        model = a @ coef
        new = sums > _USABLE * model
        if np.array_equal(new, lit):
            break
        lit = new
    return coef


def _bright(sums: np.ndarray, fraction: float) -> np.ndarray:
    """Lenslets whose windowed sum is above ``fraction`` of the typical lit lenslet's.

    The typical lit lenslet is the median of those above a fifth of the 90th percentile, so that a
    frame that is mostly dark (a small field stop) still has a lit reference.
    """
    lit = sums > 0.2 * np.percentile(sums, 90)
    return sums > fraction * float(np.median(sums[lit]))


def _fit_lattice(idx: np.ndarray, cm: np.ndarray, usable: np.ndarray):
    """Least-squares affine lattice fit with iterative outlier rejection; returns origin, basis, mask."""
    design = np.column_stack([np.ones(len(idx)), idx.astype(np.float64)])
    keep = usable.copy()
    for _ in range(10):
        if keep.sum() < 6:
            raise ValueError(f"only {int(keep.sum())} lenslets are usable for a lattice fit (need ≥ 6); "
                             "is the white image lit and in focus?")
        coef = scipy.linalg.lstsq(design[keep], cm[keep])[0]  # (3, 2): origin, a1, a2 (as rows)
        res = np.hypot(*(cm - design @ coef).T)
        thr = max(4.5 * 1.2 * float(np.median(res[keep])), 0.02)
        new = usable & (res <= thr)
        if np.array_equal(new, keep):
            break
        keep = new
    return coef[0], coef[1:].T, keep, res


def find_lattice(white: np.ndarray, grid: str = "square", dark: ArrayLike = None, *,
                 max_iter: int = 20, tol_px: float = 1e-3) -> LensletLattice:
    """Measure the lenslet lattice of a white (radiometry) image.

    Parameters
    ----------
    white : (Y, X) white image (any real dtype).
    grid : ``"square"`` or ``"hex"``; a hexagonal grid's orientation (rows along x or y) is detected.
    dark : camera dark level subtracted first: a scalar or a (Y, X) image.
    max_iter, tol_px : centroid passes at most, and the largest move (px, anywhere in the frame)
        of the fitted centres below which they stop.

    Returns
    -------
    LensletLattice, with the reference lenslet ``(0, 0)`` the one nearest the image centre. Its
    ``residual_px`` is the RMS distance of the lenslet centres measured in the last pass from the
    fitted lattice: per-lenslet noise and lenslet-to-lenslet irregularity, which the fit of all
    lenslets averages down.

    Raises
    ------
    ValueError : non-2-D or constant input, no visible lattice, a pitch below 4 px or above a
        third of the image, a lattice of the other grid type, or too few usable lenslets.
    """
    if grid not in ("square", "hex"):
        raise ValueError(f"grid: {grid!r} is not 'square' or 'hex'")
    img = _subtract_dark(_as_image(white, "white image"), dark, "white image")
    if img.size == 0 or not np.ptp(img) > 0:
        raise ValueError(f"white image is constant (every pixel is {img.flat[0] if img.size else 'missing'}); "
                         "no lenslets to measure")
    h, w = img.shape
    if min(h, w) < 3 * MIN_PITCH_PX:
        raise ValueError(f"white image {img.shape} is too small to hold 3 lenslets of ≥ {MIN_PITCH_PX:g} px")
    k = _fourier_estimate(img)
    basis, rows_along = _choose_basis(np.linalg.inv(k), grid)
    pitch = float(min(np.hypot(*basis[:, 0]), np.hypot(*basis[:, 1])))
    if pitch < MIN_PITCH_PX:
        raise ValueError(f"lenslet pitch {pitch:.3g} px is too fine: centroids need ≥ {MIN_PITCH_PX:g} px "
                         "per lenslet")
    if pitch > min(h, w) / 3.0:
        raise ValueError(f"lenslet pitch {pitch:.3g} px is too coarse for a {h}×{w} image: "
                         f"fewer than 3 lenslets across (pitch must be ≤ {min(h, w) / 3.0:.3g} px)")
    _check_grid(basis, grid)
    origin = _phase_origin(img, basis)

    # Two passes on the image as it is bring the windows onto the lenslets; their intensities then
    # give the vignetting envelope, which is divided out so that an intensity gradient across a
    # lenslet does not pull its centroid.
    for pass_no in range(2):
        idx, cm, sums = _measure(img, origin, basis, _WINDOW * _inradius(basis))
        if len(idx) < 6:
            raise ValueError(f"only {len(idx)} whole lenslets fit inside the white image; need ≥ 6")
        if pass_no == 1:  # windows now on the lenslets: their sums give the envelope
            coef = _fit_envelope(cm, sums, (h, w))
        origin, basis, keep, res = _fit_lattice(idx, cm, _bright(sums, 0.2) & np.isfinite(cm).all(axis=1))
    flat = img / _envelope_image(coef, (h, w))
    corners = np.array([[0, 0], [0, w - 1], [h - 1, 0], [h - 1, w - 1]], dtype=np.float64)

    # A window pulls its centroid towards its own centre: a window at w measures
    # m ≈ c + B (w − c) for a lenslet centred at c, with B (2×2, entries < 1) set by the lenslet's
    # profile. B is measured once by moving every window of a central region by a known step;
    # then each pass solves c = w + (I − B)⁻¹ (m − w) for every lenslet and fits the lattice to
    # those centres.
    def centres(image: np.ndarray, origin: np.ndarray, basis: np.ndarray, gain: Optional[np.ndarray]):
        idx, cm, sums = _measure(image, origin, basis, _WINDOW * _inradius(basis))
        if len(idx) < 6:
            raise ValueError(f"only {len(idx)} whole lenslets fit inside the white image; need ≥ 6")
        w_pred = origin + idx @ basis.T
        c = cm if gain is None else w_pred + (cm - w_pred) @ gain.T
        usable = _bright(sums, _USABLE) & np.isfinite(c).all(axis=1)
        return idx, c, cm, usable

    half = int(math.ceil(_PULL_REGION_LENSLETS / 2 * max(np.hypot(*basis[:, 0]), np.hypot(*basis[:, 1]))))
    y0, x0 = max(0, h // 2 - half), max(0, w // 2 - half)
    region = flat[y0:y0 + 2 * half, x0:x0 + 2 * half]
    shifted = origin - np.array([y0, x0])
    idx0, _, cm0, use0 = centres(region, shifted, basis, None)
    pull = np.empty((2, 2))
    for axis in range(2):
        step = np.zeros(2)
        step[axis] = _PROBE_PX
        idx1, _, cm1, use1 = centres(region, shifted + step, basis, None)
        _, a, b = np.intersect1d(idx0[:, 0] * 1_000_003 + idx0[:, 1], idx1[:, 0] * 1_000_003 + idx1[:, 1],
                                 return_indices=True)
        ok = use0[a] & use1[b]
        pull[:, axis] = np.median((cm1[b] - cm0[a])[ok], axis=0) / _PROBE_PX
    gain = np.linalg.inv(np.eye(2) - pull)
    for _ in range(max_iter):
        idx, c, cm, usable = centres(flat, origin, basis, gain)
        new_origin, new_basis, keep, res = _fit_lattice(idx, c, usable)
        st = (corners - origin) @ np.linalg.inv(basis).T
        moved = float(np.abs(new_origin + st @ new_basis.T - corners).max())
        origin, basis = new_origin, new_basis
        if moved < tol_px:
            break
    # Reference lenslet: the one nearest the image centre.
    centre = np.array([(h - 1) / 2.0, (w - 1) / 2.0])
    shift = np.rint(np.linalg.solve(basis, centre - origin))
    origin = origin + basis @ shift
    rms = float(np.sqrt(np.mean(res[keep] ** 2)))
    return LensletLattice(grid=grid, origin_px=tuple(origin), vectors_px=tuple(map(tuple, basis.T)),
                          residual_px=rms, n_lenslets=int(keep.sum()), n_rejected=int(len(idx) - keep.sum()),
                          rows_along=rows_along)


# ----------------------------------------------------------------------------- rectification
@dataclass(frozen=True)
class Rectification:
    """How a raw frame maps onto the rectified grid (see :func:`plan_rectification`).

    Attributes
    ----------
    period : ``(n_y, n_x)`` rectified pixels per lenslet period.
    n_periods : ``(K_y, K_x)`` whole periods in the output; ``output_shape = (K_y n_y, K_x n_x)``.
    first_lenslet : lattice index ``(i, j)`` of the raw lenslet that becomes rectified lenslet
        ``(0, 0)`` (centred at ``((n_y − 1)/2, (n_x − 1)/2)``).
    matrix, offset : raw ``(y, x)`` = ``matrix @ (row, col) + offset`` (px), for
        :func:`scipy.ndimage.affine_transform`.
    """

    period: tuple[int, int]
    n_periods: tuple[int, int]
    first_lenslet: tuple[int, int]
    matrix: tuple[tuple[float, float], tuple[float, float]]
    offset: tuple[float, float]

    @property
    def output_shape(self) -> tuple[int, int]:
        """``(K_y·n_y, K_x·n_x)`` rectified pixels."""
        return (self.n_periods[0] * self.period[0], self.n_periods[1] * self.period[1])

    def to_dict(self) -> dict[str, Any]:
        """Plain, YAML-safe dict (for a run's provenance)."""
        return {
            "period": list(self.period),
            "n_periods": list(self.n_periods),
            "first_lenslet": list(self.first_lenslet),
            "output_shape": list(self.output_shape),
            "matrix": [list(row) for row in self.matrix],
            "offset": list(self.offset),
        }


def plan_rectification(shape: Sequence[int], lattice: LensletLattice, pixels_per_lenslet: int) -> Rectification:
    """The largest block of whole lenslet periods of ``lattice`` whose samples lie inside ``shape``.

    Rectified pixel ``(u, v)`` of period cell ``(P, Q)`` samples the raw frame at the lattice
    point with fractional lattice coordinates ``(s, t)``: for a square grid
    ``s = Q + (v' − c_x)/N``, ``t = P + (u' − c_y)/N``; for a hex grid (rows along ``a₁``, the
    period cell two rows high) ``t = 2P + 2(u' − c_y)/n_y``, ``s = Q − P + (v' − c_x)/N − (u' − c_y)/n_y``,
    with ``(u', v')`` the position inside the cell and ``c = (n − 1)/2``. So the cell's lenslet sits
    at ``(c_y, c_x)`` and, on a hex grid, the next row's lenslets at the cell's corners, as in
    :mod:`lfdeconv.simulate.microlens`.
    """
    n = int(pixels_per_lenslet)
    if n != pixels_per_lenslet or n < 2:
        raise ValueError(f"pixels_per_lenslet: {pixels_per_lenslet!r} must be a whole number ≥ 2")
    h, w = int(shape[-2]), int(shape[-1])
    n_y, n_x = lattice_period(lattice.grid, n)
    c_y, c_x = (n_y - 1) / 2.0, (n_x - 1) / 2.0
    # lattice coordinates (s, t) = L @ (u, v) + l0 for output pixel (u, v) of the block starting at cell (0, 0)
    if lattice.grid == "square":
        lin = np.array([[0.0, 1.0 / n_x], [1.0 / n_y, 0.0]])
        cell = lambda p, q: np.array([q, p], dtype=np.float64)  # noqa: E731
    else:
        lin = np.array([[-1.0 / n_y, 1.0 / n_x], [2.0 / n_y, 0.0]])
        cell = lambda p, q: np.array([q - p, 2 * p], dtype=np.float64)  # noqa: E731
    l0 = -lin @ np.array([c_y, c_x])
    basis, origin = lattice.basis, np.asarray(lattice.origin_px)
    matrix = basis @ lin

    # Candidate cells: all cells whose lenslet is inside the frame; shrink to samples inside.
    inv = np.linalg.inv(basis)
    corners = np.array([[0, 0], [0, w - 1], [h - 1, 0], [h - 1, w - 1]], dtype=np.float64)
    st = (corners - origin) @ inv.T
    if lattice.grid == "square":
        pq = st[:, ::-1]
    else:
        p = st[:, 1] / 2.0
        pq = np.stack([p, st[:, 0] + p], axis=1)
    p0, q0 = np.floor(pq.min(axis=0)).astype(int)
    p1, q1 = np.ceil(pq.max(axis=0)).astype(int)

    def raw_of(u: float, v: float, pp: int, qq: int) -> np.ndarray:
        return origin + basis @ (lin @ np.array([u, v]) + l0 + cell(pp, qq))

    inv_matrix = np.linalg.inv(matrix)

    def worst_side(pa: int, pb: int, qa: int, qb: int) -> Optional[str]:
        """The output side to drop a row/column of periods from, or None when all samples are inside."""
        hh, ww = (pb - pa + 1) * n_y - 1, (qb - qa + 1) * n_x - 1
        worst, side = 0.0, None
        for u, v in ((0, 0), (0, ww), (hh, 0), (hh, ww)):
            y, x = raw_of(u, v, pa, qa)
            out = np.array([min(y, 0.0) + max(y - (h - 1), 0.0), min(x, 0.0) + max(x - (w - 1), 0.0)])
            size = float(np.abs(out).max())
            if size > worst:
                du, dv = inv_matrix @ out  # the violation seen along the output's axes
                worst = size
                side = ("top" if u == 0 else "bottom") if abs(du) >= abs(dv) else ("left" if v == 0 else "right")
        return side

    while p0 <= p1 and q0 <= q1:
        side = worst_side(p0, p1, q0, q1)
        if side is None:
            break
        if side == "top":
            p0 += 1
        elif side == "bottom":
            p1 -= 1
        elif side == "left":
            q0 += 1
        else:
            q1 -= 1
    if p0 > p1 or q0 > q1:
        raise ValueError(f"no whole lenslet period of the lattice fits inside a {h}×{w} frame")
    offset = origin + basis @ (l0 + cell(p0, q0))
    first = cell(p0, q0).astype(int)
    return Rectification(period=(n_y, n_x), n_periods=(int(p1 - p0 + 1), int(q1 - q0 + 1)),
                         first_lenslet=(int(first[0]), int(first[1])),
                         matrix=tuple(tuple(float(v) for v in row) for row in matrix),
                         offset=(float(offset[0]), float(offset[1])))


def _check_order(order: int) -> int:
    if order not in range(6):
        raise ValueError(f"order: {order!r} must be a spline order 0 … 5")
    return int(order)


def rectify(raw: np.ndarray, lattice: LensletLattice, pixels_per_lenslet: int, dark: ArrayLike = None,
            flat: Optional[np.ndarray] = None, order: int = DEFAULT_ORDER) -> np.ndarray:
    """Resample a raw frame (or a stack) onto the rectified lenslet grid.

    Parameters
    ----------
    raw : (Y, X) frame or (T, Y, X) stack; each frame is rectified alone with the same lattice.
    lattice : from :func:`find_lattice`.
    pixels_per_lenslet : ``N``, rectified pixels per pitch; the period is ``(N, N)`` on a square
        grid, ``(round(√3·N), N)`` on a hex grid.
    dark : subtracted first (scalar or (Y, X) image).
    flat : the raw (Y, X) white image; if given, the result is divided by
        :func:`rectified_flat` of it (with the same ``dark``); unlit pixels (gain 0) are set to 0.
    order : spline order of :func:`scipy.ndimage.affine_transform` (default :data:`DEFAULT_ORDER`).
        Spline orders ≥ 2 overshoot next to sharp features (a hot pixel or a bead rings to
        negative values), so each resampled frame is clipped to its own recorded range
        ``[min, max]`` (after the dark subtraction): resampling creates no value the camera did not see.

    Returns
    -------
    (K_y·n_y, K_x·n_x) or (T, …) float array (float32 in, float32 out; float64 otherwise),
    covering the whole lenslet periods of :func:`plan_rectification` (its ``first_lenslet``
    says which raw lenslet is rectified lenslet (0, 0)).
    """
    order = _check_order(order)
    arr = np.asarray(raw)
    if arr.ndim not in (2, 3):
        raise ValueError(f"raw must be a (Y, X) frame or a (T, Y, X) stack; got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number) or np.iscomplexobj(arr):
        raise ValueError(f"raw must be real numbers; got dtype {arr.dtype}")
    out_dtype = np.float32 if arr.dtype == np.float32 else np.float64
    plan = plan_rectification(arr.shape, lattice, pixels_per_lenslet)
    gain = None
    if flat is not None:
        flat = _as_image(flat, "flat")
        if flat.shape != arr.shape[-2:]:
            raise ValueError(f"flat: shape {flat.shape} does not match the raw frame {arr.shape[-2:]}")
        gain = rectified_flat(flat, lattice, pixels_per_lenslet, dark=dark, order=order)
    frames = arr[None] if arr.ndim == 2 else arr
    out = np.empty((len(frames),) + plan.output_shape, dtype=out_dtype)
    for t, frame in enumerate(frames):
        f = _subtract_dark(frame.astype(np.float64), dark, "raw")
        ndimage.affine_transform(f, np.array(plan.matrix), offset=np.array(plan.offset), output=out[t],
                                 order=order, mode="nearest")
        np.clip(out[t], f.min(), f.max(), out=out[t])  # splines ring at sharp spots; record no value never seen
        del f
        if gain is not None:
            lit = gain > 0
            out[t] = np.where(lit, out[t] / np.where(lit, gain, 1.0), 0.0)
    return out[0] if arr.ndim == 2 else out


def rectified_flat(white: np.ndarray, lattice: LensletLattice, pixels_per_lenslet: int,
                   dark: ArrayLike = None, order: int = DEFAULT_ORDER) -> np.ndarray:
    """Per-pixel gain of the rectified grid: the rectified white image with mean 1 over its lit pixels.

    Lit pixels are those above :data:`FLAT_FLOOR` × the 99th percentile of the rectified
    (dark-subtracted) white image; every other pixel gets gain 0 (unlit: no signal to model or to
    divide by). Shape as :func:`rectify`.

    This is the classic flat field: it holds the optics' own white pattern as well as the sensor's
    response. A reconstruction whose PSF already predicts that pattern needs only the part the
    model does not know, :func:`lfdeconv.raw.sensor.sensor_gain` (the white over the model's white),
    which is what ``lfdeconv run`` with ``data.raw.flat`` uses.
    """
    img = _as_image(white, "white image")
    rect = rectify(img, lattice, pixels_per_lenslet, dark=dark, order=order)
    rect = np.maximum(rect, 0.0)
    top = float(np.percentile(rect, 99))
    if not top > 0:
        raise ValueError("white image is dark after the dark subtraction; cannot form a flat field")
    lit = rect > FLAT_FLOOR * top
    return np.where(lit, rect / float(rect[lit].mean()), 0.0)


# ----------------------------------------------------------------------------- synthetic white images
def _profile_fn(profile: Union[str, Callable[[np.ndarray], np.ndarray]]) -> Callable[[np.ndarray], np.ndarray]:
    if callable(profile):
        return profile
    if profile == "pupil":
        return lambda d: np.exp(-((d / 0.42) ** 4))
    if profile == "gaussian":
        return lambda d: np.exp(-0.5 * (d / 0.18) ** 2)
    raise ValueError(f"profile: {profile!r} is not 'pupil', 'gaussian' or a callable")


def render_white_image(shape: Sequence[int], lattice: LensletLattice, *,
                       profile: Union[str, Callable[[np.ndarray], np.ndarray]] = "pupil",
                       vignetting: float = 1.0, photons: Optional[float] = None,
                       dead: Union[int, Sequence[tuple[int, int]]] = 0,
                       rng: Optional[np.random.Generator] = None) -> np.ndarray:
    """A synthetic white image of ``lattice`` (tests and benchmarks).

    Each lenslet ``(i, j)`` adds ``profile(d)`` around its centre, ``d`` the distance in pitches
    measured in lattice coordinates (so the image is a function of the lattice coordinates alone:
    an affine change of the lattice maps it exactly). Lenslets within 1.3 pitches contribute.

    Parameters
    ----------
    shape : ``(Y, X)``.
    profile : ``"pupil"`` (flat-topped disc, ``exp(−(d/0.42)⁴)``), ``"gaussian"`` (σ = 0.18
        pitch) or a callable of ``d``.
    vignetting : relative intensity at the image corners (1: none); falls off as the square of
        the distance from the image centre, in pixels of the frame.
    photons : expected photons at a lenslet centre at the image centre; ``None`` for no noise.
    dead : how many lenslets (chosen with ``rng``) are dark, or their ``(i, j)`` indices.
    rng : numpy Generator for ``dead`` and the Poisson noise.

    Returns
    -------
    (Y, X) float64 image.
    """
    h, w = int(shape[0]), int(shape[1])
    fn = _profile_fn(profile)
    if (photons is not None or (isinstance(dead, (int, np.integer)) and dead)) and rng is None:
        raise ValueError("rng: a numpy Generator is needed for photons= or a number of dead lenslets")
    if isinstance(dead, (int, np.integer)):
        idx = lattice.indices((h, w))
        chosen = rng.choice(len(idx), size=int(dead), replace=False) if dead else []
        dead_set = {(int(idx[k][0]), int(idx[k][1])) for k in chosen}
    else:
        dead_set = {(int(a), int(b)) for a, b in dead}
    if lattice.grid == "square":
        unit = np.array([[0.0, 1.0], [1.0, 0.0]]).T  # columns: nominal a1, a2 in pitches, (dy, dx)
    else:
        unit = np.array([[0.0, 1.0], [_SQRT3 / 2, 0.5]]).T
    basis, origin = lattice.basis, np.asarray(lattice.origin_px)
    inv = np.linalg.inv(basis)
    out = np.zeros((h, w))
    dead_arr = np.array(sorted(dead_set), dtype=np.int64).reshape(-1, 2)
    for r0 in range(0, h, _CHUNK_ROWS):
        rows = slice(r0, min(h, r0 + _CHUNK_ROWS))
        y = np.arange(rows.start, rows.stop, dtype=np.float64)[:, None] - origin[0]
        x = np.arange(w, dtype=np.float64)[None, :] - origin[1]
        s = inv[0, 0] * y + inv[0, 1] * x
        t = inv[1, 0] * y + inv[1, 1] * x
        i0, j0 = np.rint(s), np.rint(t)
        acc = np.zeros(s.shape)
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                ds, dt = s - (i0 + di), t - (j0 + dj)
                d = np.hypot(unit[0, 0] * ds + unit[0, 1] * dt, unit[1, 0] * ds + unit[1, 1] * dt)
                val = np.where(d < 1.3, fn(np.minimum(d, 1.3)), 0.0)
                if len(dead_arr):
                    ii, jj = (i0 + di).astype(np.int64), (j0 + dj).astype(np.int64)
                    is_dead = np.zeros(s.shape, dtype=bool)
                    for a, b in dead_arr:
                        is_dead |= (ii == a) & (jj == b)
                    val[is_dead] = 0.0
                acc += val
        out[rows] = acc
    if vignetting != 1.0:
        if not 0 <= vignetting <= 1:
            raise ValueError(f"vignetting: {vignetting!r} must be in [0, 1] (intensity at the corners)")
        yy = (np.arange(h) - (h - 1) / 2.0)[:, None]
        xx = (np.arange(w) - (w - 1) / 2.0)[None, :]
        r2 = (yy ** 2 + xx ** 2) / (((h - 1) / 2.0) ** 2 + ((w - 1) / 2.0) ** 2)
        out *= 1.0 - (1.0 - vignetting) * r2
    if photons is not None:
        out = rng.poisson(out * float(photons)).astype(np.float64)
    return out
