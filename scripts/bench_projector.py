"""Benchmark the polyphase conv2d projector against a float32 matmul timed in the same run.

Geometry (SPEC §6): 7 depths, 15 × 15 classes, 181 × 181 kernels, a 495 × 495 image, random
PSF values. Reports seconds, effective GMAC/s (``n_voxels · n_t · n_s`` multiply–accumulates per
projection, the operation count of the definition) and that rate as a fraction of the matmul
rate. Also checks on a crop that the float32 projection agrees with float64.

    python scripts/bench_projector.py
    python scripts/bench_projector.py --image 330 --repeats 2
"""
from __future__ import annotations

import argparse
import time

import torch

from _benchutil import best_time, matmul_rate

import lfdeconv

TARGET_FRACTION = 0.60  # effective MAC rate ≥ 60 % of a float32 matmul in the same run


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--nz", type=int, default=7)
    p.add_argument("--period", type=int, default=15)
    p.add_argument("--kernel", type=int, default=181)
    p.add_argument("--image", type=int, default=495)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    gen = torch.Generator().manual_seed(0)
    shape = (args.nz, args.period, args.period, args.kernel, args.kernel)
    H = torch.rand(shape, generator=gen)
    t0 = time.perf_counter()
    P = lfdeconv.LightFieldProjector(H)
    t_build = time.perf_counter() - t0
    g = torch.rand((args.nz, args.image, args.image), generator=gen)
    f = torch.rand((args.image, args.image), generator=gen)
    rate_mm = matmul_rate()
    with torch.no_grad():
        t_fwd = best_time(lambda: P.project(g), args.repeats)
        t_back = best_time(lambda: P.backproject(f), args.repeats)
    rate_mm2 = matmul_rate()  # again after, to see drift
    rate_ref = max(rate_mm, rate_mm2)  # the conservative reference: the faster of the two
    macs = args.nz * args.image**2 * args.kernel**2
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; PSF {tuple(shape)}, image {args.image}², float32")
    print(f"matmul 4096² reference: {rate_mm / 1e9:.1f} / {rate_mm2 / 1e9:.1f} GMAC/s (before / after; fractions use the faster)")
    print(f"projector set-up (Ht + both polyphase weights): {t_build:.2f} s")
    print(f"target: ≥ {TARGET_FRACTION:g} of the matmul rate")
    print("| operation | seconds | effective GMAC/s | fraction of matmul rate | target met |")
    print("|---|---|---|---|---|")
    for name, t in (("forward H g", t_fwd), ("back projection Hᵀ f", t_back)):
        frac = macs / t / rate_ref
        print(f"| {name} | {t:.3f} | {macs / t / 1e9:.1f} | **{frac:.2f}** | {'yes' if frac >= TARGET_FRACTION else '**no**'} |")
    # float32 accuracy against float64 on the same operator
    P64 = lfdeconv.LightFieldProjector(H.double())
    with torch.no_grad():
        ref = P64.project(g.double())
        err = float((P.project(g).double() - ref).abs().max() / ref.abs().max())
    print(f"float32 vs float64 forward: max relative error {err:.2e}")


if __name__ == "__main__":
    main()
