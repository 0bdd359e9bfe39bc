"""Rectification: resampling a raw frame onto the project's grid (docs/theory.md#layout).

The result is axis aligned, exactly ``N`` pixels per lenslet period, the lattice starting at
index 0, and each lenslet's axis at ``(N − 1)/2`` in its period, where :mod:`lfdeconv.simulate`
puts it. It is one affine resampling per frame (:func:`scipy.ndimage.affine_transform`, spline
order :data:`DEFAULT_ORDER`); the values are intensities per raw pixel, resampled, not
re-integrated over the rectified pixel.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional, Sequence

import numpy as np
from scipy import ndimage

from lfdeconv.raw.images import ArrayLike, as_image, subtract_dark
from lfdeconv.raw.lattice import LensletLattice
from lfdeconv.simulate.params import lattice_period

__all__ = ["DEFAULT_ORDER", "FLAT_FLOOR", "Rectification", "plan_rectification", "rectified_flat", "rectify"]

#: Spline order of :func:`rectify`. Measured by ``scripts/bench_lattice.py``: rectifying a
#: rotated 15.38-px rendering to N = 15 is off by 1e-4 RMS (5e-4 max) of the peak for a white
#: image and 8e-4 (1.4e-2) for sharp σ = 1.2 px spots (order 1: 7e-3 and 1.1e-2 RMS); RL on a
#: frame rectified from a 7.7-px raw frame loses 0.02–0.04 dB PSNR to the ideal rectified frame
#: with order 3 (order 5: the same; order 1: 0.5–0.6 dB; order 0: 1.3–1.5 dB).
DEFAULT_ORDER = 3

#: Rectified white-image values below this fraction of its 99th percentile are unlit (gain 0).
FLAT_FLOOR = 0.05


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


def check_order(order: int) -> int:
    """``order`` as an int if it is a spline order 0 … 5, else a ``ValueError``."""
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
    order = check_order(order)
    arr = np.asarray(raw)
    if arr.ndim not in (2, 3):
        raise ValueError(f"raw must be a (Y, X) frame or a (T, Y, X) stack; got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number) or np.iscomplexobj(arr):
        raise ValueError(f"raw must be real numbers; got dtype {arr.dtype}")
    out_dtype = np.float32 if arr.dtype == np.float32 else np.float64
    plan = plan_rectification(arr.shape, lattice, pixels_per_lenslet)
    gain = None
    if flat is not None:
        flat = as_image(flat, "flat")
        if flat.shape != arr.shape[-2:]:
            raise ValueError(f"flat: shape {flat.shape} does not match the raw frame {arr.shape[-2:]}")
        gain = rectified_flat(flat, lattice, pixels_per_lenslet, dark=dark, order=order)
    frames = arr[None] if arr.ndim == 2 else arr
    out = np.empty((len(frames),) + plan.output_shape, dtype=out_dtype)
    for t, frame in enumerate(frames):
        f = subtract_dark(frame.astype(np.float64), dark, "raw")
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
    img = as_image(white, "white image")
    rect = rectify(img, lattice, pixels_per_lenslet, dark=dark, order=order)
    rect = np.maximum(rect, 0.0)
    top = float(np.percentile(rect, 99))
    if not top > 0:
        raise ValueError("white image is dark after the dark subtraction; cannot form a flat field")
    lit = rect > FLAT_FLOOR * top
    return np.where(lit, rect / float(rect[lit].mean()), 0.0)
