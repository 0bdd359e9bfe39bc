"""Synthetic white images of a lenslet lattice (tests and benchmarks): :func:`render_white_image`."""
from __future__ import annotations

import math
from typing import Callable, Optional, Sequence, Union

import numpy as np

from lfdeconv.raw.images import CHUNK_ROWS
from lfdeconv.raw.lattice import LensletLattice

__all__ = ["render_white_image"]

_SQRT3 = math.sqrt(3.0)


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
    for r0 in range(0, h, CHUNK_ROWS):
        rows = slice(r0, min(h, r0 + CHUNK_ROWS))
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
