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
    """A seeded ground-truth volume ``(n_z, Y, X)``, float64, in [0, 1] with its peak at 1 (all zeros if
    ``count`` is 0).

    Units: lateral sizes are in voxels (pixels of the volume grid), axial ones in planes (depth
    indices), so the volume is unitless until it is imaged; a run scales it to photons
    (``data.synthetic.photons``) and places plane ``k`` at the ``k``-th depth of its PSF. Objects keep
    ``margin_px`` from the lateral edges; they may overlap.

    Parameters
    ----------
    kind : one of :data:`PHANTOM_KINDS`.
        ``beads``: Gaussian blobs (lateral σ 0.8–2 px, axial σ 0.6 planes) of random brightness
        0.4–1. ``filaments``: thin tubes (σ 0.8 px) along random straight segments 0.3–0.7 of the
        smaller side long, each confined to one depth plane. ``shells``: hollow spheres of radius
        3–6 px (wall σ 0.7 px). ``beads+filaments``: alternately one and the other.
    shape : ``(n_z, Y, X)``: planes, rows, columns.
    count : number of objects (0 gives an empty volume).
    rng : the generator (seed it for repeatable volumes: the same seed gives the same volume).
    depths : plane indices (0 … n_z − 1, or negative from the end) that hold objects (default all);
        the other planes stay exactly 0, as in a scene whose content lies at known depths.
    z_scale_px : lateral pixels per depth plane, so that shells are spheres in the sample (a run
        passes the plane spacing over the lateral voxel size).
    margin_px : objects' centres keep this distance (px) from the lateral edges (at most a quarter
        of the side).

    Returns
    -------
    numpy.ndarray : ``(n_z, Y, X)`` float64.

    Raises
    ------
    ValueError : an unknown ``kind``, or ``depths`` empty or outside the planes.

    Example: ``make_phantom("beads", (5, 63, 63), 12, np.random.default_rng(0), depths=[2])``: 12
    beads centred on the middle plane of five (the beads' axial tails reach into planes 1 and 3 only
    where ``depths`` allows: here they do not).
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
