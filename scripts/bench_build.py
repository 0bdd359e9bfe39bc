"""Building a projector against the exact transpose of the same H, and the bytes each weight mode holds, in one run.

    python scripts/bench_build.py                          # mouse-brain geometry (15, 11, 11, 301, 301) float32
    python scripts/bench_build.py --shape 10 8 8 141 141   # the vesicle at one voxel per pixel
    python scripts/bench_build.py --against /tmp/old       # the same, interleaved with another lfdeconv tree
    python scripts/bench_build.py --quick                  # a small PSF, seconds (tests/scripts runs it)

Per repeat, interleaved: ``transpose_psf(H)``, ``LightFieldProjector(H)`` (``weights="both"``) and
``LightFieldProjector(H, weights="shared")``; each figure is the best of the repeats, and the build
is reported as a multiple of the transpose timed in the same process (both write fresh memory, so
both pay its page faults). Numba's kernels are compiled (or loaded) on a small PSF first.

Bytes: ``projector.nbytes`` and the resident bytes the projector keeps once the caller has dropped
``H`` (RSS after ``del H`` minus RSS before ``H`` was made), for both modes.

``--against DIR`` runs this measurement in child processes alternately with ``DIR`` (a checkout
of lfdeconv, e.g. ``git worktree add /tmp/old main``) and with this tree, ``--rounds`` times, and
prints both rows: before and after in one run. About 1 minute and 3.5 GB for the default shape.
``--threads 1`` gives steadier ratios on a shared machine (a two-thread parallel region waits for
both threads to be scheduled).
"""
from __future__ import annotations

import argparse
import gc
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import torch

from _benchutil import rss_bytes

ROOT = Path(__file__).resolve().parents[1]
MOUSE = (15, 11, 11, 301, 301)
QUICK = (3, 5, 5, 41, 41)


def _psf(shape: tuple[int, ...]) -> torch.Tensor:
    torch.manual_seed(0)
    return torch.rand(shape)


def _timed(fn) -> float:
    gc.collect()
    t0 = time.perf_counter()
    result = fn()
    seconds = time.perf_counter() - t0
    del result
    return seconds


def _resident(shape: tuple[int, ...], weights: str) -> tuple[int, int]:
    """``(nbytes, resident bytes)`` of a projector whose caller has dropped ``H``."""
    import lfdeconv

    gc.collect()
    before = rss_bytes()
    H = _psf(shape)
    P = lfdeconv.LightFieldProjector(H, weights=weights)
    del H
    gc.collect()
    resident = rss_bytes() - before
    nbytes = P.nbytes
    del P
    return nbytes, resident


def measure(shape: tuple[int, ...], repeats: int) -> dict:
    """The build and transpose times (best of ``repeats``, interleaved) and the bytes of both modes."""
    import lfdeconv

    small = _psf((2, 3, 3, 9, 9))
    for weights in ("both", "shared"):  # compile or load numba's kernels
        lfdeconv.LightFieldProjector(small, weights=weights)
    lfdeconv.transpose_psf(small)
    H = _psf(shape)
    times: dict[str, list[float]] = {"transpose": [], "both": [], "shared": []}
    for _ in range(repeats):
        times["transpose"].append(_timed(lambda: lfdeconv.transpose_psf(H)))
        times["both"].append(_timed(lambda: lfdeconv.LightFieldProjector(H)))
        times["shared"].append(_timed(lambda: lfdeconv.LightFieldProjector(H, weights="shared")))
    del H
    best = {k: min(v) for k, v in times.items()}
    out = {"tree": str(Path(lfdeconv.__file__).parents[1]), "shape": list(shape), "seconds": best,
           "H_bytes": int(torch.Size(shape).numel() * 4)}
    for weights in ("both", "shared"):
        out[f"{weights}_nbytes"], out[f"{weights}_resident"] = _resident(shape, weights)
    return out


def _row(label: str, m: dict) -> str:
    s = m["seconds"]
    return (f"| {label} | {s['transpose']:.2f} | {s['both']:.2f} ({s['both'] / s['transpose']:.1f}×) | "
            f"{s['shared']:.2f} ({s['shared'] / s['transpose']:.1f}×) | "
            f"{m['both_nbytes'] / 1e6:.0f} / {m['both_resident'] / 1e6:.0f} | "
            f"{m['shared_nbytes'] / 1e6:.0f} / {m['shared_resident'] / 1e6:.0f} "
            f"({m['shared_nbytes'] / m['both_nbytes']:.2f}×) |")


HEADER = ("| tree | transpose s | build both s (× transpose) | build shared s (× transpose) | "
          "both MB (nbytes / resident) | shared MB (nbytes / resident; × both) |\n|---|---|---|---|---|---|")


def _child(tree: Path, shape: tuple[int, ...], repeats: int) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "--repeats", str(repeats),
           "--threads", str(torch.get_num_threads()), "--shape", *map(str, shape)]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=str(tree), check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--shape", type=int, nargs=5, default=None, help=f"PSF shape (default {MOUSE})")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--quick", action="store_true", help=f"a small PSF {QUICK}, one repeat")
    p.add_argument("--against", type=Path, default=None, help="another lfdeconv tree, measured interleaved")
    p.add_argument("--rounds", type=int, default=2, help="with --against: child processes per tree, alternating")
    p.add_argument("--threads", type=int, default=None, help="torch (and numba) threads (default: torch's own count)")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    shape = tuple(args.shape) if args.shape else (QUICK if args.quick else MOUSE)
    repeats = 1 if args.quick else args.repeats
    if args.child:
        print(json.dumps(measure(shape, repeats)))
        return
    print(f"PSF {shape} float32, {torch.get_num_threads()} threads, best of {repeats}\n")
    print(HEADER)
    if args.against is None:
        print(_row("this tree", measure(shape, repeats)))
        return
    results: dict[str, list[dict]] = {"before": [], "after": []}
    for _ in range(args.rounds):
        results["before"].append(_child(args.against.resolve(), shape, repeats))
        results["after"].append(_child(ROOT, shape, repeats))
    for label, runs in results.items():
        best = min(runs, key=lambda m: m["seconds"]["both"] / m["seconds"]["transpose"])
        print(_row(f"{label} ({best['tree']})", best))


if __name__ == "__main__":
    main()
