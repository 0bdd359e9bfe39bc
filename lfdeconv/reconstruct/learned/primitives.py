"""Random scene objects for training data: beads, tubes (vessels, neurites), shells and textured blobs.

Every drawing function adds objects to a volume ``(n_z, V_y, V_x)`` in place, in units where one
object's peak is about 1. Lateral sizes are in voxels; axial sizes in *planes of the training
grid*, scaled by ``planes_per_unit`` so that the same scene can be drawn on a grid ``k`` times finer
in depth (``planes_per_unit = k``) and binned back: that is how evaluation scenes avoid the inverse
crime (:class:`lfdeconv.reconstruct.learned.dataset.FinerRenderer`).

These primitives move to :mod:`lfdeconv.simulate.scenes` once that module exists; the parameters
drawn here (sizes, brightness) follow :func:`lfdeconv.simulate.phantom.make_phantom`'s beads so that
the demo's scenes lie inside the training distribution.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
from scipy.ndimage import gaussian_filter

__all__ = ["SCENE_KINDS", "draw_objects"]

SCENE_KINDS = ("beads", "tubes", "shells", "blobs")


def _axes(shape: tuple[int, int, int], planes_per_unit: float, z_scale_px: float):
    """Voxel coordinates in lateral voxels: z scaled to lateral voxels (``z_scale_px`` per training plane)."""
    n_z, Y, X = shape
    z = (np.arange(n_z, dtype=np.float64) + 0.5) / planes_per_unit - 0.5  # centres of fine planes, in training planes
    return z[:, None, None], np.arange(Y, dtype=np.float64)[None, :, None], np.arange(X, dtype=np.float64)[None, None, :]


def _centre(rng: np.random.Generator, n_planes: float, Y: int, X: int, margin: float) -> tuple[float, float, float]:
    """A centre: depth in training planes (an integer plane half of the time, as the demo's beads), y, x in voxels."""
    cz = float(rng.integers(0, int(round(n_planes)))) if rng.random() < 0.5 else rng.uniform(-0.4, n_planes - 0.6)
    return cz, rng.uniform(margin, Y - 1 - margin), rng.uniform(margin, X - 1 - margin)


def draw_beads(vol: np.ndarray, count: int, rng: np.random.Generator, planes_per_unit: float, z_scale_px: float) -> None:
    """Gaussian beads: lateral σ 0.8–2 voxels, axial σ 0.6 training planes, brightness 0.4–1."""
    z, y, x = _axes(vol.shape, planes_per_unit, z_scale_px)
    n_planes = vol.shape[0] / planes_per_unit
    margin = min(6, vol.shape[1] // 4, vol.shape[2] // 4)
    for _ in range(count):
        cz, cy, cx = _centre(rng, n_planes, vol.shape[1], vol.shape[2], margin)
        amp, s = rng.uniform(0.4, 1.0), rng.uniform(0.8, 2.0)
        vol += amp * np.exp(-((y - cy) ** 2 + (x - cx) ** 2) / (2 * s**2)) * np.exp(-(z - cz) ** 2 / (2 * 0.6**2))


def draw_tubes(vol: np.ndarray, count: int, rng: np.random.Generator, planes_per_unit: float, z_scale_px: float) -> None:
    """Curved tubes: smooth random paths (vessels σ 1.2–2 voxels, neurites 0.6–1), brightness 0.3–1, crossing depths slowly."""
    z, y, x = _axes(vol.shape, planes_per_unit, z_scale_px)
    n_z, Y, X = vol.shape
    n_planes = n_z / planes_per_unit
    for _ in range(count):
        sigma = rng.uniform(1.2, 2.0) if rng.random() < 0.4 else rng.uniform(0.6, 1.0)
        amp = rng.uniform(0.3, 1.0)
        pos = np.array([rng.uniform(-0.4, n_planes - 0.6), rng.uniform(0, Y - 1), rng.uniform(0, X - 1)])
        angle = rng.uniform(0, 2 * np.pi)
        dz = rng.normal(0, 0.03)  # training planes per voxel of path
        length = rng.uniform(0.4, 1.0) * max(Y, X)
        tube = np.zeros_like(vol)
        step = 0.5 * sigma
        for _ in range(int(length / step)):
            angle += rng.normal(0, 0.08)
            pos += step * np.array([dz, np.sin(angle), np.cos(angle)])
            pos[0] = np.clip(pos[0], -0.4, n_planes - 0.6)
            lo_y, hi_y = int(max(pos[1] - 3 * sigma, 0)), int(min(pos[1] + 3 * sigma + 1, Y))
            lo_x, hi_x = int(max(pos[2] - 3 * sigma, 0)), int(min(pos[2] + 3 * sigma + 1, X))
            if lo_y >= hi_y or lo_x >= hi_x:
                continue
            sz = max(sigma / z_scale_px, 0.35)  # axial σ in training planes (the tube's radius, at least a third of a plane)
            blob = np.exp(-((y[:, lo_y:hi_y] - pos[1]) ** 2 + (x[:, :, lo_x:hi_x] - pos[2]) ** 2) / (2 * sigma**2)
                          - (z - pos[0]) ** 2 / (2 * sz**2))
            np.maximum(tube[:, lo_y:hi_y, lo_x:hi_x], blob, out=tube[:, lo_y:hi_y, lo_x:hi_x])
        vol += amp * tube


def draw_shells(vol: np.ndarray, count: int, rng: np.random.Generator, planes_per_unit: float, z_scale_px: float) -> None:
    """Hollow spheres (vesicles, nuclei's envelopes): radius 3–8 voxels, wall σ 0.7 voxels, brightness 0.4–1."""
    z, y, x = _axes(vol.shape, planes_per_unit, z_scale_px)
    n_planes = vol.shape[0] / planes_per_unit
    margin = min(6, vol.shape[1] // 4, vol.shape[2] // 4)
    for _ in range(count):
        cz, cy, cx = _centre(rng, n_planes, vol.shape[1], vol.shape[2], margin)
        radius, amp = rng.uniform(3.0, 8.0), rng.uniform(0.4, 1.0)
        r = np.sqrt((y - cy) ** 2 + (x - cx) ** 2 + ((z - cz) * z_scale_px) ** 2)
        vol += amp * np.exp(-((r - radius) ** 2) / (2 * 0.7**2))


def draw_blobs(vol: np.ndarray, count: int, rng: np.random.Generator, planes_per_unit: float, z_scale_px: float) -> None:
    """Textured blobs (cells, tissue): soft ellipsoids of 3–10 voxels, ×(0.3–1) smooth random texture."""
    z, y, x = _axes(vol.shape, planes_per_unit, z_scale_px)
    n_planes = vol.shape[0] / planes_per_unit
    margin = min(6, vol.shape[1] // 4, vol.shape[2] // 4)
    texture = gaussian_filter(rng.standard_normal(vol.shape), sigma=(0.7 * planes_per_unit, 1.5, 1.5))
    texture = np.clip(0.65 + 0.35 * texture / (texture.std() or 1.0), 0.0, 1.0)
    for _ in range(count):
        cz, cy, cx = _centre(rng, n_planes, vol.shape[1], vol.shape[2], margin)
        ry, rx = rng.uniform(3.0, 10.0, size=2)
        rz = rng.uniform(0.5, 1.5)  # training planes
        amp = rng.uniform(0.3, 1.0)
        d = np.sqrt(((y - cy) / ry) ** 2 + ((x - cx) / rx) ** 2 + ((z - cz) / rz) ** 2)
        vol += amp * texture / (1.0 + np.exp((d - 1.0) / 0.15))


_DRAW: dict[str, Callable[..., None]] = {"beads": draw_beads, "tubes": draw_tubes, "shells": draw_shells, "blobs": draw_blobs}


def draw_objects(kind: str, vol: np.ndarray, count: int, rng: np.random.Generator, *, planes_per_unit: float = 1.0,
                 z_scale_px: float = 4.0) -> None:
    """Add ``count`` objects of ``kind`` (one of :data:`SCENE_KINDS`) to ``vol`` ``(n_z, V_y, V_x)`` in place.

    ``planes_per_unit``: planes of ``vol`` per training plane (1 on the training grid, ``k`` on a
    grid ``k`` times finer in depth). ``z_scale_px``: lateral voxels per training plane (shells are
    spheres in the sample).
    """
    if kind not in _DRAW:
        raise ValueError(f"unknown scene kind {kind!r}; choose from {list(SCENE_KINDS)}")
    _DRAW[kind](vol, count, rng, planes_per_unit, z_scale_px)
