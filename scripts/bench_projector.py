"""Benchmark the polyphase conv2d projector against a float32 matmul timed in the same run.

Geometry (SPEC §6): 7 depths, 15 × 15 classes, 181 × 181 kernels, a 495 × 495 image, random
PSF values. Reports seconds, effective GMAC/s (``n_voxels · n_t · n_s`` multiply–accumulates per
projection, the operation count of the definition) and that rate as a fraction of the matmul
rate. Also checks on a crop that the float32 projection agrees with float64.

    python scripts/bench_projector.py
    python scripts/bench_projector.py --image 330 --repeats 2
    python scripts/bench_projector.py --voxels 15 5 3 1     # coarser voxel grids, same run

With ``--voxels`` the volume has ``s`` voxels per 15-pixel lenslet per axis; the effective MACs
are then ``n_voxels · n_t · n_s`` with the coarser voxel count.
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
    p.add_argument("--voxels", type=int, nargs="+", default=None,
                   help="voxels per lenslet s to measure (default: the period, one voxel per pixel)")
    args = p.parse_args()
    gen = torch.Generator().manual_seed(0)
    voxels = args.voxels or [args.period]
    rate_mm = matmul_rate()
    rows = []
    for s in voxels:
        shape = (args.nz, s, s, args.kernel, args.kernel)
        H = torch.rand(shape, generator=gen)
        t0 = time.perf_counter()
        P = lfdeconv.LightFieldProjector(H, lenslet_period=(args.period, args.period))
        t_build = time.perf_counter() - t0
        vol_shape = P.volume_shape((args.image, args.image))
        g = torch.rand(vol_shape, generator=gen)
        f = torch.rand((args.image, args.image), generator=gen)
        image = (args.image, args.image)
        with torch.no_grad():
            t_fwd = best_time(lambda: P.project(g, image_shape=image), args.repeats)
            t_back = best_time(lambda: P.backproject(f), args.repeats)
        macs = g.numel() * args.kernel**2  # n_voxels · n_t · n_s
        weights_mb = (P.weight_forward.numel() + P.weight_back.numel()) * 4 / 1e6
        rows.append((s, tuple(vol_shape), t_build, t_fwd, t_back, macs, H.numel() * 4 / 1e6, weights_mb))
        if s == voxels[-1]:
            P64 = lfdeconv.LightFieldProjector(H.double(), lenslet_period=(args.period, args.period))
            with torch.no_grad():
                ref = P64.project(g.double(), image_shape=image)
                err = float((P.project(g, image_shape=image).double() - ref).abs().max() / ref.abs().max())
    rate_mm2 = matmul_rate()  # again after, to see drift
    rate_ref = max(rate_mm, rate_mm2)  # the conservative reference: the faster of the two
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; {args.nz} depths, {args.period}-pixel lenslets, "
          f"kernel {args.kernel}², image {args.image}², float32")
    print(f"matmul 4096² reference: {rate_mm / 1e9:.1f} / {rate_mm2 / 1e9:.1f} GMAC/s (before / after; fractions use the faster)")
    print(f"target: ≥ {TARGET_FRACTION:g} of the matmul rate")
    print("| voxels per lenslet s | volume | operation | seconds | effective GMAC/s | fraction of matmul rate | target met | set-up s | H MB | weights MB |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for s, vol, t_build, t_fwd, t_back, macs, h_mb, w_mb in rows:
        for name, t in (("forward H g", t_fwd), ("back projection Hᵀ f", t_back)):
            frac = macs / t / rate_ref
            print(f"| {s} | {vol} | {name} | {t:.3f} | {macs / t / 1e9:.1f} | **{frac:.2f}** | "
                  f"{'yes' if frac >= TARGET_FRACTION else '**no**'} | {t_build:.2f} | {h_mb:.0f} | {w_mb:.0f} |")
    print(f"float32 vs float64 forward (s = {voxels[-1]}): max relative error {err:.2e}")


if __name__ == "__main__":
    main()
