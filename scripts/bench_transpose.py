"""Benchmark ``lfdeconv.transpose_psf`` against a plain ``clone()`` of the same PSF, in one process.

Prints one table: for each geometry the seconds of ``clone`` and of the transpose (best of
``--repeats``), their ratio, and the peak memory of the transpose relative to ``|H| + |Ht|``.
Geometries: the Raytrix R29 region (n_y, n_x) = (95, 55) and its swap (55, 95) with 181 × 181
kernels, and the paper's Table 1 cases that fit in memory. ``--nz`` lowers the depth count;
cases whose ``H + Ht`` exceeds ``--max-gb`` get fewer depths automatically (the table says so).

    python scripts/bench_transpose.py            # all cases
    python scripts/bench_transpose.py --nz 2 --only r29
"""
from __future__ import annotations

import argparse
import gc

import torch

from _benchutil import PeakRSS, available_bytes, best_time, rss_bytes

import lfdeconv

R29 = [("R29 (95x55)", 95, 55, 181), ("R29 swapped (55x95)", 55, 95, 181)]
TABLE1 = [  # (n_s = n_t, n_x = n_y, paper's seconds for n_z = 11)
    (111, 11, 0.2), (221, 11, 1.0), (331, 11, 2.9), (551, 11, 9.1), (771, 11, 19.6),
    (1101, 11, 42.6), (127, 21, 1.2), (187, 31, 5.3), (307, 51, 74.7),
]
PAPER_R29_SECONDS = 24.4
TARGET_RATIO = 3.0  # transpose time ≤ 3 × copy time
TARGET_PEAK = 1.1  # peak memory ≤ 1.1 × (|H| + |Ht|)


def run_case(name: str, n_z: int, n_y: int, n_x: int, n_k: int, repeats: int, max_bytes: float, paper_s: float | None):
    per_depth = n_y * n_x * n_k * n_k * 4
    nz_used = max(1, min(n_z, int(max_bytes // (2.2 * per_depth))))
    if 2.2 * per_depth > max_bytes:
        return f"| {name} | {n_z} | – | – | – | – | – | skipped: one depth needs {2 * per_depth / 1e9:.1f} GB | – |"
    gc.collect()
    base = rss_bytes()
    H = torch.rand((nz_used, n_y, n_x, n_k, n_k), dtype=torch.float32)
    size = H.numel() * 4
    t_clone = best_time(lambda H=H: H.clone(), repeats)
    gc.collect()
    with PeakRSS() as peak:
        Ht = lfdeconv.transpose_psf(H)
    del Ht
    gc.collect()
    t_tr = best_time(lambda H=H: lfdeconv.transpose_psf(H), repeats)
    peak_ratio = (peak.peak - base) / (2 * size)
    seconds_11 = t_tr * 11 / nz_used
    paper = f"{paper_s:.1f}" if paper_s is not None else "–"
    del H
    gc.collect()
    meets = "yes" if t_tr <= TARGET_RATIO * t_clone and peak_ratio <= TARGET_PEAK else "**no**"
    return (
        f"| {name} | {nz_used} | {size / 1e9:.2f} | {t_clone:.3f} | {t_tr:.3f} | **{t_tr / t_clone:.2f}** | "
        f"{peak_ratio:.2f} | {seconds_11:.2f} s (paper: {paper} s) | {meets} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--nz", type=int, default=11, help="depths per case (default 11, as in the paper)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--max-gb", type=float, default=None, help="memory budget for H + Ht (default: 60%% of available)")
    parser.add_argument("--only", choices=["r29", "table1", "all"], default="all")
    args = parser.parse_args()
    max_bytes = (args.max_gb * 1e9) if args.max_gb else 0.6 * available_bytes()
    lfdeconv.transpose_psf(torch.rand((1, 3, 3, 5, 5)))  # compile the kernel once (cached on disk)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; budget {max_bytes / 1e9:.1f} GB for H + Ht; "
          f"targets: transpose ≤ {TARGET_RATIO:g} × clone, peak ≤ {TARGET_PEAK:g} × (|H| + |Ht|)")
    print("| geometry (n_y x n_x, kernel) | n_z | H GB | clone s | transpose s | ratio | peak / (H + Ht) | scaled to n_z = 11 | target met |")
    print("|---|---|---|---|---|---|---|---|---|")
    if args.only in ("r29", "all"):
        for name, n_y, n_x, n_k in R29:
            print(run_case(f"{name}, {n_k}²", args.nz, n_y, n_x, n_k, args.repeats, max_bytes, PAPER_R29_SECONDS), flush=True)
    if args.only in ("table1", "all"):
        for n_k, n_c, paper_s in TABLE1:
            print(run_case(f"{n_c}x{n_c}, {n_k}²", args.nz, n_c, n_c, n_k, args.repeats, max_bytes, paper_s), flush=True)


if __name__ == "__main__":
    main()
