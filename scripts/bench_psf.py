"""Time the light-field PSF simulation of the 10x / NA 0.3 preset against a reference of known cost.

7 depths from −150 to 150 µm, 15 × 15 classes. The reference is a float32 4096² matmul (and a
complex128 1024² FFT) timed in the same process; the script prints the simulation time as a
multiple of each, which is far more stable than bare seconds on a shared machine.

    python scripts/bench_psf.py                       # minimum unaliased and default sampling
    python scripts/bench_psf.py --oversampling 3 --dtype float32 --threshold 1e-2
"""
from __future__ import annotations

import argparse
import time

import torch

from lfdeconv.simulate import load_optics, minimum_oversampling, required_oversampling, simulate_psf


def best_of(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def reference_times() -> tuple[float, float]:
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(4096, 4096, generator=gen)
    b = torch.randn(4096, 4096, generator=gen)
    matmul = best_of(lambda: a @ b, 3)
    x = torch.randn(1024, 1024, dtype=torch.complex128, generator=gen)
    fft = best_of(lambda: torch.fft.fft2(x), 5)
    return matmul, fft


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="lfm_10x_na03")
    parser.add_argument("--oversampling", type=int, nargs="*", default=None,
                        help="samples per pixel to time (default: the minimum unaliased and the default)")
    parser.add_argument("--dtype", choices=["float64", "float32"], nargs="*", default=["float64", "float32"])
    parser.add_argument("--threshold", type=float, default=1e-3, help="support threshold")
    args = parser.parse_args()
    optics = load_optics(args.preset)
    depths = [-150.0, -100.0, -50.0, 0.0, 50.0, 100.0, 150.0]
    qs = args.oversampling or sorted({minimum_oversampling(optics), required_oversampling(optics)})
    print(f"preset {args.preset}: period {optics.period}, {len(depths)} depths {depths[0]}..{depths[-1]} µm, "
          f"torch threads {torch.get_num_threads()}")
    print(f"oversampling: minimum unaliased {minimum_oversampling(optics)}, default {required_oversampling(optics)}")
    matmul0, fft0 = reference_times()
    print(f"reference: float32 4096² matmul {matmul0:.3f} s ({2 * 4096 ** 3 / matmul0 / 1e9:.1f} GFLOP/s), "
          f"complex128 1024² FFT {fft0 * 1e3:.1f} ms")
    for q in qs:
        for name in args.dtype:
            dtype = getattr(torch, name)
            start = time.perf_counter()
            psf = simulate_psf(optics, depths, oversampling=q, dtype=dtype, support_threshold=args.threshold)
            elapsed = time.perf_counter() - start
            matmul1, fft1 = reference_times()
            print(f"q={q} {name} threshold {args.threshold:g}: {elapsed:.2f} s = "
                  f"{elapsed / ((matmul0 + matmul1) / 2):.1f} matmuls = {elapsed / ((fft0 + fft1) / 2):.0f} FFTs; "
                  f"H {tuple(psf.H.shape)}, {psf.computed_classes} classes computed, reference drift "
                  f"{matmul1 / matmul0:.2f}×")
            matmul0, fft0 = matmul1, fft1
    print(psf.summary())


if __name__ == "__main__":
    main()
