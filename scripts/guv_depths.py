"""How deep the vesicle reaches: ring radius and intensity per plane of a wide-range reconstruction.

A membrane-stained vesicle is a spherical shell, so each plane of a good reconstruction shows a ring
of radius ``r(z) = sqrt(R² − (z − z₀)²)``. This script finds the ring's centre in the z-MIP, the ring
radius in each plane (the peak of the azimuthal mean of the plane about that centre), fits the sphere,
and prints a table per plane: radius, fitted radius, the plane's share of the volume's intensity.

    lfdeconv run configs/guv_experimental.yaml --set "scene.depths_um=[-13.5,-12,...,13.5]" \\
        --set output.dir=runs/guv_wide
    python scripts/guv_depths.py runs/guv_wide/volume.tif

Run time: about a second.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lfdeconv.io import read_volume  # noqa: E402


def radial_profile(plane: np.ndarray, centre: tuple[float, float], step: float) -> tuple[np.ndarray, np.ndarray]:
    """Azimuthal mean of ``plane`` in rings of width ``step`` pixels about ``centre``: (radii px, means)."""
    yy, xx = np.indices(plane.shape)
    r = np.hypot(yy - centre[0], xx - centre[1])
    bins = (r / step).astype(int)
    sums = np.bincount(bins.ravel(), plane.ravel())
    counts = np.bincount(bins.ravel())
    keep = counts > 0
    return (np.arange(len(sums))[keep] + 0.5) * step, sums[keep] / counts[keep]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("volume")
    args = ap.parse_args(argv)
    vol, info = read_volume(args.volume)
    vol = vol.astype(np.float64)
    depths = np.asarray(info.depths_um, dtype=np.float64)
    dx = float(info.spacing_um[-1])
    mip = vol.max(axis=0)
    # the ring's centre: the centroid of the brightest 5 % of the z-MIP (the membrane)
    w = np.where(mip > np.percentile(mip, 95), mip, 0.0)
    yy, xx = np.indices(mip.shape)
    centre = (float((w * yy).sum() / w.sum()), float((w * xx).sum() / w.sum()))
    radii, shares = [], vol.sum(axis=(1, 2)) / vol.sum()
    rmax = min(centre[0], centre[1], mip.shape[0] - centre[0], mip.shape[1] - centre[1])
    for plane in vol:
        r, prof = radial_profile(plane, centre, 1.0)
        inside = r < rmax
        radii.append(float(r[inside][np.argmax(prof[inside])]) * dx)
    radii = np.asarray(radii)
    # r² = R² − (z − z0)²  ⇔  r² + z² = (R² − z0²) + 2 z0 z: linear least squares in (R² − z0², z0),
    # on the planes whose ring is clear of the centre
    ok = radii > 2.0
    (c0, z0), *_ = np.linalg.lstsq(np.c_[np.ones(ok.sum()), 2 * depths[ok]], radii[ok] ** 2 + depths[ok] ** 2,
                                   rcond=None)
    R = float(np.sqrt(c0 + z0 ** 2))
    print(f"ring centre (y, x) = ({centre[0] * dx:.2f}, {centre[1] * dx:.2f}) µm; sphere fit: R = {R:.2f} µm, "
          f"equator at z0 = {z0:+.2f} µm (planes with a ring radius > 2 µm)")
    print("| z (µm) | ring radius (µm) | sphere fit (µm) | share of the intensity |")
    print("|---|---|---|---|")
    for z, r, s in zip(depths, radii, shares):
        fit = np.sqrt(max(R ** 2 - (z - z0) ** 2, 0.0))
        print(f"| {z:+.1f} | {r:.2f} | {fit:.2f} | {100 * s:.1f} % |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
