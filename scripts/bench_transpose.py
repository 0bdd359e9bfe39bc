"""Benchmark ``lfdeconv.transpose_psf`` against one copy of the same PSF, in one process.

Prints one table: for each geometry the seconds (best of ``--repeats``, the candidates timed in
interleaved rounds so that a shared machine's slow spells hit all alike) of

* ``clone``: ``H.clone()``, torch's copy into fresh memory (the target's reference);
* ``np copy``: ``H.numpy().copy()``, numpy's copy (memcpy) into a fresh numpy array;
* ``transpose``: ``transpose_psf(H)`` into fresh memory;
* ``into out=``: the copy ``out.copy_(H)`` and ``transpose_psf(H, out=Ht)`` into memory already
  written once (no page faults: the gather's own speed), with ``--prefaulted``;

the ratios transpose / clone and transpose / np copy, and the peak memory of the transpose
relative to ``|H| + |Ht|``. Geometries: the Raytrix R29 region (n_y, n_x) = (95, 55) and its swap
(55, 95) with 181 × 181 kernels, and the paper's Table 1 cases that fit in memory. ``--nz``
lowers the depth count; cases whose buffers exceed ``--max-gb`` get fewer depths automatically.

    python scripts/bench_transpose.py            # all cases
    python scripts/bench_transpose.py --nz 2 --only r29 --prefaulted
    python scripts/bench_transpose.py --nz 2 --only r29 --cpu-time   # on a shared machine
"""
from __future__ import annotations

import argparse
import gc
import time

import torch

from _benchutil import PeakRSS, available_bytes, rss_bytes

import lfdeconv

R29 = [("R29 (95x55)", 95, 55, 181), ("R29 swapped (55x95)", 55, 95, 181)]
TABLE1 = [  # (n_s = n_t, n_x = n_y, paper's seconds for n_z = 11)
    (111, 11, 0.2), (221, 11, 1.0), (331, 11, 2.9), (551, 11, 9.1), (771, 11, 19.6),
    (1101, 11, 42.6), (127, 21, 1.2), (187, 31, 5.3), (307, 51, 74.7),
]
PAPER_R29_SECONDS = 24.4
TARGET_RATIO = 1.2  # transpose time ≤ 1.2 × clone time
TARGET_PEAK = 1.05  # peak memory ≤ 1.05 × (|H| + |Ht|)


CLOCK = time.perf_counter  # --cpu-time: time.thread_time


def interleaved(fns: dict, repeats: int) -> dict:
    """Best seconds of each callable over ``repeats`` rounds, one call of each per round (results dropped)."""
    best = {k: float("inf") for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = CLOCK()
            result = fn()
            best[k] = min(best[k], CLOCK() - t0)
            del result
            gc.collect()
    return best


def run_case(name, n_z, n_y, n_x, n_k, repeats, max_bytes, paper_s, prefaulted):
    per_depth = n_y * n_x * n_k * n_k * 4
    buffers = 4.2 if prefaulted else 2.2  # H, a fresh result (and out, Ht for --prefaulted)
    nz_used = max(1, min(n_z, int(max_bytes // (buffers * per_depth))))
    if buffers * per_depth > max_bytes:
        return f"| {name} | {n_z} | – | – | – | – | – | – | – | skipped: one depth needs {2 * per_depth / 1e9:.1f} GB | – |"
    gc.collect()
    base = rss_bytes()
    H = torch.rand((nz_used, n_y, n_x, n_k, n_k), dtype=torch.float32)
    size = H.numel() * 4
    gc.collect()
    with PeakRSS() as peak:
        Ht = lfdeconv.transpose_psf(H)
    del Ht
    gc.collect()
    peak_ratio = (peak.peak - base) / (2 * size)
    t = interleaved(
        {"clone": lambda H=H: H.clone(), "np": lambda H=H: H.numpy().copy(), "tr": lambda H=H: lfdeconv.transpose_psf(H)},
        repeats,
    )
    pre = "–"
    if prefaulted:
        out = torch.empty_like(H).fill_(0)
        Ht = lfdeconv.transpose_psf(H)
        tp = interleaved(
            {"copy": lambda H=H, out=out: out.copy_(H), "tr": lambda H=H, Ht=Ht: lfdeconv.transpose_psf(H, out=Ht)}, repeats
        )
        pre = f"{tp['copy']:.3f} / {tp['tr']:.3f} (**{tp['tr'] / tp['copy']:.2f}**)"
        del out, Ht
    seconds_11 = t["tr"] * 11 / nz_used
    paper = f"{paper_s:.1f}" if paper_s is not None else "–"
    del H
    gc.collect()
    ratio = t["tr"] / t["clone"]
    meets = "yes" if ratio <= TARGET_RATIO and peak_ratio <= TARGET_PEAK else "**no**"
    return (
        f"| {name} | {nz_used} | {size / 1e9:.2f} | {t['clone']:.3f} | {t['np']:.3f} | {t['tr']:.3f} | **{ratio:.2f}** | "
        f"{t['tr'] / t['np']:.2f} | {pre} | {peak_ratio:.3f} | {seconds_11:.2f} s (paper: {paper} s) | {meets} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--nz", type=int, default=11, help="depths per case (default 11, as in the paper)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--max-gb", type=float, default=None, help="memory budget for H + Ht (default: 60%% of available)")
    parser.add_argument("--only", choices=["r29", "table1", "all"], default="all")
    parser.add_argument("--prefaulted", action="store_true", help="also time copy and transpose into memory written before")
    parser.add_argument("--cpu-time", action="store_true",
                        help="one thread, timed by its CPU time (user + system, page faults included): steadier "
                             "than wall time while other jobs share the cores")
    args = parser.parse_args()
    if args.cpu_time:
        global CLOCK
        CLOCK = time.thread_time
        torch.set_num_threads(1)
    max_bytes = (args.max_gb * 1e9) if args.max_gb else 0.6 * available_bytes()
    lfdeconv.transpose_psf(torch.rand((1, 3, 3, 5, 5)))  # compile the kernel once (cached on disk)
    clock = "CPU time of one thread" if args.cpu_time else "wall time"
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {clock}; budget {max_bytes / 1e9:.1f} GB for H + Ht; "
          f"targets: transpose ≤ {TARGET_RATIO:g} × clone, peak ≤ {TARGET_PEAK:g} × (|H| + |Ht|)")
    print("| geometry (n_y x n_x, kernel) | n_z | H GB | clone s | np copy s | transpose s | / clone | / np copy "
          "| into out=: copy / transpose s (ratio) | peak / (H + Ht) | scaled to n_z = 11 | target met |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    if args.only in ("r29", "all"):
        for name, n_y, n_x, n_k in R29:
            print(run_case(f"{name}, {n_k}²", args.nz, n_y, n_x, n_k, args.repeats, max_bytes, PAPER_R29_SECONDS, args.prefaulted), flush=True)
    if args.only in ("table1", "all"):
        for n_k, n_c, paper_s in TABLE1:
            print(run_case(f"{n_c}x{n_c}, {n_k}²", args.nz, n_c, n_c, n_k, args.repeats, max_bytes, paper_s, args.prefaulted), flush=True)


if __name__ == "__main__":
    main()
