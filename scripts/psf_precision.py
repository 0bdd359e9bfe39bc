"""Is single precision accurate enough for the PSF simulation? float32 against float64, same optics.

Simulates the preset's PSF in both precisions and prints: the largest difference of H (relative to
its peak, and relative to each value above 1e-3 of the peak), the difference of each pattern's
collected power, the difference of a projection of a phantom (both projections in float64), and
the difference of an RL reconstruction from the two (float64 arithmetic, noise-free data), next to
each reconstruction's own error against the truth. Timings of the two simulations are printed as
multiples of a same-run matmul.

    python scripts/psf_precision.py                       # lfm_10x_na03, 7 depths (about a minute)
    python scripts/psf_precision.py --preset small --depths -6 -3 0 3 6
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

import lfdeconv
from lfdeconv.reconstruct.metrics import volume_metrics
from lfdeconv.simulate.phantom import make_phantom
from lfdeconv.reconstruct import RichardsonLucy
from lfdeconv.simulate import simulate_psf


def matmul_s() -> float:
    gen = torch.Generator().manual_seed(0)
    a, b = torch.randn(2048, 2048, generator=gen), torch.randn(2048, 2048, generator=gen)
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - start)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="lfm_10x_na03")
    parser.add_argument("--depths", type=float, nargs="*", default=[-150.0, -100.0, -50.0, 0.0, 50.0, 100.0, 150.0])
    parser.add_argument("--lenslets", type=int, default=10, help="image size in lenslets")
    parser.add_argument("--iterations", type=int, default=10, help="RL iterations")
    args = parser.parse_args()
    print(f"preset {args.preset}, depths {args.depths}, torch threads {torch.get_num_threads()}")
    runs = {}
    for dtype in (torch.float64, torch.float32):
        m0 = matmul_s()
        start = time.perf_counter()
        runs[dtype] = simulate_psf(args.preset, args.depths, dtype=dtype)
        elapsed = time.perf_counter() - start
        m1 = matmul_s()
        print(f"simulate {dtype}: {elapsed:.2f} s = {elapsed / ((m0 + m1) / 2):.1f} matmuls (float32 2048²)")
    h64, h32 = runs[torch.float64].H, runs[torch.float32].H.double()
    assert runs[torch.float64].supports == runs[torch.float32].supports, "the precisions chose different supports"
    peak = float(h64.max())
    diff = (h32 - h64).abs()
    big = h64 > 1e-3 * peak
    print(f"H {tuple(h64.shape)}: max |H32 − H64| / max H64 = {float(diff.max()) / peak:.2e}; "
          f"max relative error where H64 > 1e-3·peak = {float((diff[big] / h64[big]).max()):.2e}")
    cf64, cf32 = runs[torch.float64].collected_fraction, runs[torch.float32].collected_fraction.double()
    print(f"collected power per pattern: max relative difference {float(((cf32 - cf64) / cf64).abs().max()):.2e}")

    n_z, n_y = h64.shape[0], h64.shape[1]
    side = args.lenslets * n_y
    rng = np.random.default_rng(0)
    truth = torch.from_numpy(make_phantom("beads+filaments", (n_z, side, side), 12, rng))
    p64, p32 = lfdeconv.LightFieldProjector(h64), lfdeconv.LightFieldProjector(h32)
    f64, f32 = p64.forward_project(truth), p32.forward_project(truth)
    print(f"projection of a {tuple(truth.shape)} phantom: ‖f32 − f64‖ / ‖f64‖ = "
          f"{float((f32 - f64).norm() / f64.norm()):.2e}, max |f32 − f64| / max f64 = "
          f"{float((f32 - f64).abs().max() / f64.max()):.2e}")
    rec64 = RichardsonLucy(p64, max_iter=args.iterations)(f64)
    rec32 = RichardsonLucy(p32, max_iter=args.iterations)(f64)
    m64 = volume_metrics(truth.numpy(), rec64.numpy())
    m32 = volume_metrics(truth.numpy(), rec32.numpy())
    print(f"RL, {args.iterations} iterations on the float64 data: ‖rec(H32) − rec(H64)‖ / ‖rec(H64)‖ = "
          f"{float((rec32 - rec64).norm() / rec64.norm()):.2e}; against the truth: PSNR {m64['psnr_db']:.3f} dB "
          f"(H64) vs {m32['psnr_db']:.3f} dB (H32), NRMSE {m64['nrmse']:.5f} vs {m32['nrmse']:.5f}")


if __name__ == "__main__":
    main()
