"""Frames per second of a time series on the Dask engine: workers, threads against processes, frames per task.

Run from the repository root (about 10 min on this project's 2-core machine)::

    python scripts/bench_series.py [--frames 64] [--iterations 40] [--weights-only]

Then the projector's memory modes: back projection with ``weights="both"`` against
``weights="shared"`` (time and projector memory, ratios to "both" in the same run).

The series is the demo geometry (simulated "small" optics, 5 depths, 63 x 63 px): the demo's
image resampled with Poisson noise, ``--frames`` times. Each configuration writes the series
into an OME-Zarr store (``output.format: zarr``). It prints the reconstruction frames per second
(the series step of the run, without the cluster's start), the ratio to one worker of the same
kind and B = 1, and the peak resident memory per worker (thread workers share the benchmark's
process, so theirs is that process's peak so far).
"""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from lfdeconv.config import demo_mapping
from lfdeconv.config import config_from_mapping
from lfdeconv.io import read_image, write_image
from lfdeconv.pipeline.run import execute
from lfdeconv.pipeline.engine import EngineOptions


def _series(folder: Path, n_frames: int) -> Path:
    """The demo's PSF and a (T, Y, X) series from its image; returns the PSF path."""
    cfg = config_from_mapping(demo_mapping(), [f"output.dir={folder / 'demo'}", "output.figure=null"], base_dir=folder)
    execute(cfg, quiet=True)
    image, _ = read_image(folder / "demo" / "image.tif")
    rng = np.random.default_rng(0)
    write_image(folder / "series.tif", rng.poisson(np.clip(image, 0, None), size=(n_frames, *image.shape))
                .astype(np.float32))
    return folder / "demo" / "psf.npz"


def weights_table(repeats: int = 5) -> None:
    """Back projection with ``weights="both"`` (the exact Ht's weight) against ``"shared"`` (the forward weight's
    transposes): projector memory and time per back projection, measured in the same run."""
    import time

    import torch

    import lfdeconv

    print("\n| PSF (n_z, n_y, n_x, n_t, n_s) | image | weights | projector MiB | backproject s | time ratio | memory ratio |")
    print("|---|---|---|---|---|---|---|")
    for shape, image in (((5, 7, 7, 41, 41), (63, 63)), ((7, 15, 15, 91, 91), (150, 150))):
        H = torch.rand(shape, generator=torch.Generator().manual_seed(0))
        f = torch.rand(image, generator=torch.Generator().manual_seed(1))
        base = None
        for mode in ("both", "shared"):
            P = lfdeconv.LightFieldProjector(H, weights=mode)
            P.back_project(f)
            best = float("inf")
            for _ in range(repeats):
                t0 = time.perf_counter()
                P.back_project(f)
                best = min(best, time.perf_counter() - t0)
            base = base or (best, P.nbytes)
            print(f"| {shape} | {image[0]} x {image[1]} | {mode} | {P.nbytes / 2**20:.1f} | {best:.4f} | "
                  f"{best / base[0]:.2f} | {P.nbytes / base[1]:.2f} |", flush=True)
            del P


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=64)
    ap.add_argument("--iterations", type=int, default=40)
    ap.add_argument("--weights-only", action="store_true", help="only the projector-memory table")
    args = ap.parse_args()
    if args.weights_only:
        weights_table()
        return
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        psf = _series(folder, args.frames)
        rows, base, shape = [], {}, None
        for processes in (False, True):
            for workers in (1, 2):
                for batch in (1, 2, 4):
                    out = folder / f"run_{processes}_{workers}_{batch}"
                    cfg = config_from_mapping({
                        "psf": {"file": str(psf)}, "scene": {"background": 2.0},
                        "reconstruction": {"method": "rl", "iterations": args.iterations},
                        "data": {"images": [str(folder / "series.tif")]},
                        "output": {"dir": str(out), "format": "zarr"}}, base_dir=folder)
                    metrics = execute(cfg, quiet=True, engine=EngineOptions(workers, processes, None, batch))
                    shape = metrics["psf_shape"]
                    seconds = next(v for k, v in metrics["timings_s"].items() if k.startswith("reconstruct series"))
                    fps = args.frames / seconds
                    kind = "processes" if processes else "threads"
                    base.setdefault(kind, fps)
                    peak = max(metrics["engine"]["peak_rss_bytes"].values()) / 2**20
                    rows.append((kind, workers, batch, metrics["engine"]["torch_threads"], fps, fps / base[kind], peak))
                    print(json.dumps(rows[-1]), flush=True)
    print(f"\n{args.frames} frames of 63 x 63 px, PSF {' x '.join(map(str, shape))} (demo geometry), RL "
          f"{args.iterations} iterations, float32\n")
    print("| workers | kind | B | torch threads each | frames/s | ratio to 1 worker, B = 1 | peak memory per worker (MiB) |")
    print("|---|---|---|---|---|---|---|")
    for kind, workers, batch, threads, fps, ratio, peak in rows:
        print(f"| {workers} | {kind} | {batch} | {threads} | {fps:.2f} | {ratio:.2f} | {peak:.0f} |")
    weights_table()  # last: its larger projector would raise the peak memory of the thread workers above


if __name__ == "__main__":
    main()
