"""The lenslet lattice of a raw camera frame: :class:`LensletLattice`, its geometry and its YAML file.

Lattice model (pixels of the raw frame, ``(y, x)``, measured from the centre of pixel (0, 0)):
lenslet ``(i, j)`` is centred at ``origin + i·a₁ + j·a₂``.

* square grid: ``a₁`` runs along a row (≈ +x), ``a₂`` along a column (≈ +y);
* hexagonal grid with rows along x (the project's convention): ``a₁`` ≈ ``p·(0, 1)`` and
  ``a₂`` ≈ ``p·(√3/2, 1/2)``, the next row half a pitch further along x;
* hexagonal grid with rows along y: ``a₁`` ≈ ``p·(1, 0)``, ``a₂`` ≈ ``p·(1/2, √3/2)``. Such a
  frame rectifies with its axes swapped (output x follows the rows), so that the output is the
  project's rows-along-x period.

:func:`lfdeconv.raw.lattice_fit.find_lattice` measures it from a white image;
:func:`lfdeconv.raw.rectification.rectify` resamples a frame onto the project's grid.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence, Union

import numpy as np
import yaml

__all__ = ["INLINE_KEYS", "LensletLattice", "check_conventions", "lattice_from_mapping", "pitch_text", "sites_inside"]

_SQRT3 = math.sqrt(3.0)

#: The keys of an inline lattice (``data.raw.lattice: {pitch_px: 33, origin_px: [16, 16]}``).
INLINE_KEYS = ("pitch_px", "origin_px", "angle_deg", "rows_along")

#: Largest |angle| (degrees) of ``a₁`` from its nominal axis: a square grid turned further is the
#: same grid with its vectors relabelled; a hex grid turned by 30° has its rows along the other axis.
_MAX_ANGLE_DEG = {"square": 45.0, "hex": 30.0}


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
        for name, vec in zip(("a₁", "a₂"), vectors):
            if not math.hypot(*vec) > 0:
                raise ValueError(f"vectors_px: {name} is {vec}, of zero length: not a lattice (each vector is "
                                 "the step (dy, dx) in px from a lenslet to its neighbour)")
        det = vectors[0][0] * vectors[1][1] - vectors[0][1] * vectors[1][0]
        if not abs(det) > 1e-6 * (math.hypot(*vectors[0]) * math.hypot(*vectors[1])):
            raise ValueError(f"vectors_px {vectors} are parallel: not a lattice")
        for name in ("residual_px", "n_lenslets", "n_rejected"):
            value = getattr(self, name)
            if isinstance(value, (int, float)) and not (value >= 0 and math.isfinite(value)):
                raise ValueError(f"{name}: {value!r} must be >= 0")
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
        return sites_inside(np.asarray(self.origin_px), self.basis, shape, margin=-0.5)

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
            lattice = cls(**{k: v for k, v in d.items() if k in fields})
        except (TypeError, ValueError) as exc:  # e.g. origin_px: 5, residual_px: abc
            raise ValueError(f"lenslet lattice: {exc}; expected origin_px: [y, x], vectors_px: [[dy, dx], [dy, dx]] "
                             "in pixels and plain numbers elsewhere") from None
        check_conventions(lattice, "lenslet lattice")
        _check_derived(lattice, d)
        return lattice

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


def check_conventions(lattice: LensletLattice, where: str) -> None:
    """Refuse a basis that breaks the module's conventions (``ValueError`` naming ``where``).

    ``a₁`` must lie within 45° (square) or 30° (hex) of its nominal axis and ``a₂`` within 30° of
    where the grid puts it: a negated or swapped vector describes the same centres but mirrors or
    transposes the rectified frame.
    """
    limit = _MAX_ANGLE_DEG[lattice.grid]
    angle = lattice.angle_deg
    axis = "+x" if lattice.rows_along == "x" else "+y"
    if abs(angle) > limit:
        raise ValueError(f"{where}: vectors_px a₁ = {lattice.vectors_px[0]} is turned {angle:+.1f}° from {axis}, "
                         f"beyond ±{limit:g}° (a negated or swapped vector mirrors the rectified frame); write a₁ "
                         f"as the step to the next lenslet along {axis}, as `lfdeconv calibrate` does")
    nominal = LensletLattice.regular(lattice.grid, 1.0, angle, (0.0, 0.0), lattice.rows_along).vectors_px[1]
    a2 = np.asarray(lattice.vectors_px[1])
    cos = float(a2 @ np.asarray(nominal)) / float(np.hypot(*a2))
    if cos < math.cos(math.radians(30.0)):
        want = "+y" if lattice.grid == "square" else "the next row"
        raise ValueError(f"{where}: vectors_px a₂ = {lattice.vectors_px[1]} does not point to {want} "
                         f"(nominally {tuple(round(v, 3) for v in nominal)} per px of pitch); a negated a₂ mirrors "
                         "the rectified frame: write it as `lfdeconv calibrate` does")


def _check_derived(lattice: LensletLattice, d: Mapping[str, Any]) -> None:
    """A file's ``pitch_px`` and ``angle_deg`` (written for the reader) must agree with its ``vectors_px``."""
    if "pitch_px" in d:
        try:
            given = [float(v) for v in d["pitch_px"]]
        except (TypeError, ValueError):
            given = None
        if given is None or len(given) != 2 or not np.allclose(given, lattice.pitch_px, rtol=1e-6, atol=1e-6):
            raise ValueError(f"lenslet lattice: pitch_px {d['pitch_px']!r} disagrees with the lengths of vectors_px "
                             f"{[round(p, 6) for p in lattice.pitch_px]}; pitch_px and angle_deg are written for "
                             "the reader and follow from vectors_px: edit vectors_px (or recalibrate) and delete "
                             "pitch_px and angle_deg")
    if "angle_deg" in d:
        given_angle = d["angle_deg"]
        if (not isinstance(given_angle, (int, float)) or isinstance(given_angle, bool)
                or not abs(float(given_angle) - lattice.angle_deg) <= 1e-6):
            raise ValueError(f"lenslet lattice: angle_deg {given_angle!r} disagrees with vectors_px "
                             f"({lattice.angle_deg:+.6f}°); angle_deg follows from vectors_px: edit vectors_px "
                             "(or recalibrate) and delete pitch_px and angle_deg")


def lattice_from_mapping(mapping: Mapping[str, Any], grid: str, where: str = "data.raw.lattice") -> LensletLattice:
    """An inline lattice ``{pitch_px, origin_px, angle_deg}`` (already-rectified frames, a known lattice).

    Parameters
    ----------
    mapping : ``pitch_px`` (px: one number, or ``[along the rows, to the next row]``), ``origin_px``
        (``[y, x]`` px: the centre of any one lenslet), ``angle_deg`` (default 0, as
        :attr:`LensletLattice.angle_deg`) and, for a hex grid, ``rows_along`` (``x`` (default) or ``y``).
    grid : ``"square"`` or ``"hex"``.
    where : the key named in errors.

    Returns the :class:`LensletLattice`, ``residual_px`` 0 and no lenslets counted (nothing measured).
    A bad value is a ``ValueError`` that names ``where.key``.
    """
    if not isinstance(mapping, Mapping):
        raise ValueError(f"{where}: expected a lattice file or a mapping of {list(INLINE_KEYS[:3])}, got {mapping!r}")
    unknown = sorted(set(mapping) - set(INLINE_KEYS))
    if unknown:
        hint = (" (a lattice with vectors_px belongs in a lattice file)" if "vectors_px" in unknown
                else " (the grid is data.raw.grid)" if "grid" in unknown else "")
        raise ValueError(f"{where}: unknown key {where}.{unknown[0]}{hint}; an inline lattice takes {list(INLINE_KEYS)}")
    for key in ("pitch_px", "origin_px"):
        if key not in mapping:
            raise ValueError(f"{where}: missing {where}.{key} (an inline lattice needs pitch_px and origin_px, "
                             "e.g. {pitch_px: 33, origin_px: [16, 16]} for 33 px lenslets starting at pixel 0)")
    pitch = _numbers(mapping["pitch_px"], f"{where}.pitch_px", (1, 2))
    if len(pitch) == 1:
        pitch = pitch * 2
    if not all(p > 0 for p in pitch):
        raise ValueError(f"{where}.pitch_px: a pitch is > 0 px, got {mapping['pitch_px']!r}")
    origin = _numbers(mapping["origin_px"], f"{where}.origin_px", (2,))
    angle = _numbers(mapping.get("angle_deg", 0.0), f"{where}.angle_deg", (1,))[0]
    limit = _MAX_ANGLE_DEG.get(grid, 45.0)
    if abs(angle) > limit:
        raise ValueError(f"{where}.angle_deg: {angle:g}° is beyond ±{limit:g}° (a {grid} grid turned further is "
                         "the same grid at a smaller angle" + (", or rows_along the other axis)" if grid == "hex" else ")"))
    rows_along = mapping.get("rows_along", "x")
    if rows_along not in ("x", "y") or (grid == "square" and rows_along != "x"):
        raise ValueError(f"{where}.rows_along: {rows_along!r} must be 'x'" + (" or 'y'" if grid == "hex" else
                         " for a square grid (rows_along is for a hex grid)"))
    try:
        one = LensletLattice.regular(grid, pitch[0], angle, (origin[0], origin[1]), rows_along)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
    if pitch[1] == pitch[0]:
        return one
    a2 = tuple(pitch[1] / pitch[0] * v for v in one.vectors_px[1])  # to the next row: its own pitch
    return LensletLattice(grid, one.origin_px, (one.vectors_px[0], a2), rows_along=rows_along)


def _numbers(value: Any, key: str, lengths: tuple[int, ...]) -> list[float]:
    """``value`` as a list of finite floats of one of ``lengths`` (a lone number for length 1)."""
    items = [value] if not isinstance(value, (list, tuple)) else list(value)
    ok = len(items) in lengths and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in items)
    if not ok or not all(math.isfinite(float(v)) for v in items):
        want = {(1,): "a number", (2,): "[y, x]", (1, 2): "a number or two numbers"}[lengths]
        raise ValueError(f"{key}: expected {want} (finite, px or degrees), got {value!r}")
    return [float(v) for v in items]


def pitch_text(lattice: LensletLattice) -> str:
    """The lattice's pitch as a log line or a figure title says it.

    ``"pitch 15.3870 px along x, 15.4100 px along y"`` for a square grid; for a hex grid along a
    row and to the next row (:attr:`LensletLattice.pitch_px`, 4 decimals).
    """
    p1, p2 = lattice.pitch_px
    if lattice.grid == "square":
        return f"pitch {p1:.4f} px along x, {p2:.4f} px along y"
    return f"pitch {p1:.4f} px along the rows, {p2:.4f} px to the next row"


def sites_inside(origin: np.ndarray, basis: np.ndarray, shape: Sequence[int], margin: float) -> np.ndarray:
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
