"""The choices of a raw-frame reconstruction, measured on the real vesicle data (examples/guv).

Each variant runs ``configs/guv_experimental.yaml`` with a few keys changed and is compared plane by
plane with napari-LF's reconstruction (``scripts/compare_guv.py``'s registration and correlation).
The PSF of each rectified pitch is simulated once and reused. Prints a Markdown table: variant, mean
and worst plane correlation with napari-LF, z-MIP correlation, seconds per RL iteration and the share
of each step.

    python scripts/bench_guv.py                 # all variants (7 runs; about 15 minutes on 2 cores)
    python scripts/bench_guv.py --quick         # the flat-field and interpolation variants only

Correlation with napari-LF is agreement with another RL reconstruction of the same frame, not
accuracy against a truth; it is what a user migrating from napari-LF checks first.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lfdeconv.config import load_config  # noqa: E402
from lfdeconv.io import read_volume  # noqa: E402
from lfdeconv.reconstruct.metrics import match_grid, plane_correlations  # noqa: E402
from lfdeconv.pipeline.run import execute  # noqa: E402

CONFIG = ROOT / "configs" / "guv_experimental.yaml"
NAPARI = ROOT / "examples" / "guv" / "output_stack-10.tif"

VARIANTS = [  # (name, overrides, needs its own PSF)
    ("default: N = 8, gain, cubic, auto background", [], False),
    ("flat: divide", ["data.raw.flat=divide"], False),
    ("flat: none", ["data.raw.flat=none"], False),
    ("linear interpolation (order 1)", ["data.raw.order=1"], False),
    ("background 0", ["scene.background=0"], False),
    ("30 iterations", ["reconstruction.iterations=30"], False),
    ("N = 12 (bins by 3 to napari-LF's grid)", ["data.raw.pixels_per_lenslet=12"], True),
]
QUICK = {"default: N = 8, gain, cubic, auto background", "flat: divide", "flat: none", "linear interpolation (order 1)"}


def compare(volume_path: Path, n: int) -> tuple[np.ndarray, float]:
    import tifffile

    ours, _ = read_volume(volume_path)
    ref = tifffile.imread(NAPARI).astype(np.float64)[::-1]
    a, b, _ = match_grid(ours.astype(np.float64), ref, n // 4)
    return plane_correlations(a, b), float(plane_correlations(a.max(axis=0)[None], b.max(axis=0)[None])[0])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="only the flat-field and interpolation variants")
    ap.add_argument("--out", default=None, help="folder for the runs (default: a temporary folder)")
    args = ap.parse_args(argv)
    base = Path(args.out or tempfile.mkdtemp(prefix="bench_guv_"))
    psf_of: dict[int, Path] = {}
    rows = []
    for name, overrides, _ in VARIANTS:
        if args.quick and name not in QUICK:
            continue
        n = next((int(o.split("=")[1]) for o in overrides if o.startswith("data.raw.pixels_per_lenslet")), 8)
        out = base / f"run{len(rows)}"
        sets = [*overrides, f"output.dir={out}", "output.figure=null"]
        if n in psf_of:
            sets += ["psf.simulate=null", f"psf.file={psf_of[n]}"]
        else:
            sets += ["psf.save=psf.npz"]
        t0 = time.perf_counter()
        metrics = execute(load_config(CONFIG, sets), quiet=True)
        wall = time.perf_counter() - t0
        psf_of.setdefault(n, out / "psf.npz")
        corr, mip = compare(out / "volume.tif", n)
        t = metrics["timings_s"]
        iters = metrics["frames"][0]["iterations"]
        rl = next(v for k, v in t.items() if k.startswith("reconstruct"))
        rows.append((name, float(np.mean(corr)), float(np.min(corr)), mip, rl / iters, wall, metrics["psf_shape"]))
        print(f"{name}: mean correlation {np.mean(corr):.3f}, planes {np.round(corr, 3).tolist()}", flush=True)
    print()
    print("| variant | PSF shape | mean plane correlation | worst plane | z-MIP correlation | s / RL iteration |")
    print("|---|---|---|---|---|---|")
    for name, mean, worst, mip, per_it, wall, shape in rows:
        print(f"| {name} | {tuple(shape)} | {mean:.3f} | {worst:.3f} | {mip:.3f} | {per_it:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
