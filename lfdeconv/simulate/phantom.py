"""Ground-truth test volumes ``(n_z, Y, X)``: beads, filaments and shells, seeded and in [0, 1]."""
from __future__ import annotations

from typing import Sequence

import numpy as np

PHANTOM_KINDS = ("beads", "filaments", "beads+filaments", "shells")


def make_phantom(
    kind: str,
    shape: tuple[int, int, int],
    count: int,
    rng: np.random.Generator,
    *,
    depths: Sequence[int] | None = None,
    z_scale_px: float = 4.0,
    margin_px: int = 6,
) -> np.ndarray:
    """A test volume ``(n_z, Y, X)`` (float64, peak 1).

    Parameters
    ----------
    kind : one of :data:`PHANTOM_KINDS`.
        ``beads``: Gaussian blobs (lateral σ 0.8–2 px, axial σ 0.6 planes) of random brightness.
        ``filaments``: thin tubes (σ 0.8 px) along random straight segments, each confined to one
        depth plane. ``shells``: hollow spheres of radius 3–6 px. ``beads+filaments``: half each.
    shape : ``(n_z, Y, X)``.
    count : number of objects.
    rng : the generator (seed it for repeatable volumes).
    depths : depth planes that hold objects (default all); the others stay empty, as in a scene
        whose content lies at known depths.
    z_scale_px : pixels per depth plane, for the isotropic shells.
    margin_px : objects keep this distance from the lateral edges.
    """
    if kind not in PHANTOM_KINDS:
        raise ValueError(f"unknown phantom {kind!r}; choose one of {list(PHANTOM_KINDS)}")
    n_z, Y, X = shape
    if depths is not None:
        if not len(depths) or any(not -n_z <= int(d) < n_z for d in depths):
            raise ValueError(f"depths {list(depths)} must be a non-empty list of plane indices in 0..{n_z - 1}")
        depths = [int(d) % n_z for d in depths]  # order kept: it decides the random draws
    planes = list(range(n_z)) if depths is None else list(depths)
    z, y, x = np.meshgrid(np.arange(n_z), np.arange(Y), np.arange(X), indexing="ij")
    vol = np.zeros(shape, dtype=np.float64)
    margin = min(margin_px, Y // 4, X // 4)
    for k in range(count):
        kind_k = kind if kind != "beads+filaments" else ("beads" if k % 2 == 0 else "filaments")
        cz = float(rng.choice(planes))
        cy = rng.uniform(margin, Y - 1 - margin)
        cx = rng.uniform(margin, X - 1 - margin)
        amp = rng.uniform(0.4, 1.0)
        if kind_k == "beads":
            s = rng.uniform(0.8, 2.0)
            vol += amp * np.exp(-((y - cy) ** 2 + (x - cx) ** 2) / (2 * s**2) - (z - cz) ** 2 / (2 * 0.6**2)) * (
                np.isin(z, planes) if depths is not None else 1.0
            )
        elif kind_k == "filaments":
            angle = rng.uniform(0, np.pi)
            length = rng.uniform(0.3, 0.7) * min(Y, X)
            t = np.clip(((y - cy) * np.sin(angle) + (x - cx) * np.cos(angle)) / length, -0.5, 0.5) * length
            py, px = cy + t * np.sin(angle), cx + t * np.cos(angle)
            d2 = (y - py) ** 2 + (x - px) ** 2
            vol += amp * np.exp(-d2 / (2 * 0.8**2)) * (z == int(cz))
        else:
            r = rng.uniform(3.0, 6.0)
            d = np.sqrt((y - cy) ** 2 + (x - cx) ** 2 + ((z - cz) * z_scale_px) ** 2)
            vol += amp * np.exp(-((d - r) ** 2) / (2 * 0.7**2)) * (np.isin(z, planes) if depths is not None else 1.0)
    peak = vol.max()
    return vol / peak if peak > 0 else vol
