"""The PSF support threshold's trade: kernel size and dropped light against RL time and accuracy.

One reference PSF is simulated with a very low threshold (3e-5 by default; 1e-5 gives 619-px
kernels on lfm_10x_na03, 5 GB in float64 and minutes to simulate). For each threshold
``t`` the script crops it exactly as ``simulate_psf(support_threshold=t)`` does (per depth, the
centred square box holding every value above ``t`` times that depth's maximum; zeros beyond it),
which equals a separate simulation at ``t`` up to the window-truncation level (~1e-6 of the
peak). A phantom is imaged with the reference PSF (noise-free, plus a constant background, so
that only the model error shows) and reconstructed by Richardson-Lucy with each threshold's PSF.

The same is done with Poisson noise added. Printed per threshold: the kernel size, the largest
fraction of a voxel's collected light that the crop drops, one RL iteration's time as a multiple
of a float32 4096² matmul timed next to it (best of interleaved rounds; and relative to the 1e-3
row), and each reconstruction's PSNR against the truth and its relative distance from the
reconstruction with the reference PSF.

    python scripts/threshold_tradeoff.py                       # lfm_10x_na03, 3 depths, a few minutes on 2 cores
    python scripts/threshold_tradeoff.py --preset small --depths -6 -3 0 3 6 --lenslets 12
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


def matmul_s(repeats: int = 3) -> float:
    gen = torch.Generator().manual_seed(0)
    a, b = torch.randn(4096, 4096, generator=gen), torch.randn(4096, 4096, generator=gen)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - start)
    return best


def crop_like_the_simulator(H: torch.Tensor, threshold: float) -> tuple[torch.Tensor, list[int]]:
    """Per depth: zero outside the centred square box holding every value > threshold·max(H[z]);
    then crop every depth to the largest box. Returns the PSF and the per-depth kernel sizes."""
    n_t = H.shape[-1]
    c = n_t // 2
    halves = []
    for z in range(H.shape[0]):
        footprint = H[z].amax(dim=(0, 1))
        keep = footprint > threshold * float(footprint.max())
        rows = torch.nonzero(keep.any(dim=1)).flatten()
        cols = torch.nonzero(keep.any(dim=0)).flatten()
        halves.append(max(c - int(rows.min()), int(rows.max()) - c, c - int(cols.min()), int(cols.max()) - c))
    r = max(halves)
    out = torch.zeros(*H.shape[:3], 2 * r + 1, 2 * r + 1, dtype=H.dtype)  # one copy of the kept part
    for z, h in enumerate(halves):
        out[z, ..., r - h:r + h + 1, r - h:r + h + 1] = H[z, ..., c - h:c + h + 1, c - h:c + h + 1]
    return out, [2 * h + 1 for h in halves]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="lfm_10x_na03")
    parser.add_argument("--depths", type=float, nargs="*", default=[-100.0, 0.0, 100.0])
    parser.add_argument("--thresholds", type=float, nargs="*", default=[1e-2, 3e-3, 1e-3, 3e-4, 1e-4])
    parser.add_argument("--reference", type=float, default=3e-5, help="threshold of the reference PSF")
    parser.add_argument("--lenslets", type=int, default=8, help="image size in lenslets")
    parser.add_argument("--iterations", type=int, default=20, help="RL iterations per reconstruction")
    parser.add_argument("--timed", type=int, default=2, help="RL iterations timed per threshold and round")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved timing rounds")
    parser.add_argument("--photons", type=float, default=1000.0, help="peak photons of the noisy image")
    args = parser.parse_args()
    torch.manual_seed(0)
    print(f"preset {args.preset}, depths {args.depths} µm, torch threads {torch.get_num_threads()}")
    start = time.perf_counter()
    ref = simulate_psf(args.preset, args.depths, support_threshold=args.reference)
    print(f"reference PSF (threshold {args.reference:g}): {tuple(ref.H.shape)}, simulated in "
          f"{time.perf_counter() - start:.1f} s; its own crop drops at most "
          f"{float(ref.cropped_energy.max()) / ref.collected_fraction_theory:.1e} of the collected light")
    H_ref = ref.H  # float32, the simulation's default (memory: the reference kernels are the largest)
    n_z, n_y = H_ref.shape[0], H_ref.shape[1]
    side = args.lenslets * n_y
    truth = torch.from_numpy(make_phantom("beads+filaments", (n_z, side, side), 12, np.random.default_rng(0))).float()
    clean = lfdeconv.LightFieldProjector(H_ref).forward_project(truth)
    background = 1e-3 * float(clean.max())
    images = {"clean": clean + background}  # noise-free: only the model error shows
    scale = args.photons / float(clean.max())
    noisy = torch.poisson((clean + background).double() * scale, generator=torch.Generator().manual_seed(1))
    images["noisy"] = (noisy / scale).float()  # Poisson noise at --photons peak photons, back in the same units
    del clean
    collected = H_ref.double().sum(dim=(-2, -1))  # (n_z, n_y, n_x), light kept by the reference

    def reconstructions(H: torch.Tensor) -> dict[str, torch.Tensor]:
        P = lfdeconv.LightFieldProjector(H, background=background)
        return {k: RichardsonLucy(P, max_iter=args.iterations)(f).double() for k, f in images.items()}

    ref_recs = reconstructions(H_ref)
    crops = {t: crop_like_the_simulator(H_ref, t) for t in sorted(args.thresholds, reverse=True)}
    rows = []
    for t, (H_t, sizes) in crops.items():
        dropped = float(((collected - H_t.double().sum(dim=(-2, -1))) / collected).max())
        recs = reconstructions(H_t)
        quality = {}
        for k, rec in recs.items():
            m = volume_metrics(truth.double().numpy(), rec.numpy())
            quality[k] = (m["psnr_db"], m["nrmse"], float((rec - ref_recs[k]).norm() / ref_recs[k].norm()))
        rows.append([t, H_t.shape[-1], sizes, dropped, quality])
    # One RL iteration per threshold, in interleaved rounds, each against a matmul timed next to it;
    # the best round counts (a shared machine's slow spells then hit every threshold alike).
    projectors = {t: lfdeconv.LightFieldProjector(H_t, background=background) for t, (H_t, _) in crops.items()}
    best = {t: float("inf") for t in crops}
    f = images["clean"]
    for t, P in projectors.items():
        RichardsonLucy(P, max_iter=1)(f)  # warm-up
    for _ in range(args.rounds):
        for t, P in projectors.items():
            m0 = matmul_s(1)
            t0 = time.perf_counter()
            RichardsonLucy(P, max_iter=args.timed)(f)
            per_iter = (time.perf_counter() - t0) / args.timed
            best[t] = min(best[t], per_iter / ((m0 + matmul_s(1)) / 2))
    base = best.get(1e-3, next(iter(best.values())))
    m_ref = {k: volume_metrics(truth.double().numpy(), r.numpy()) for k, r in ref_recs.items()}
    print(f"\n{args.iterations} RL iterations, float32, image {side}² px, data from the {args.reference:g} PSF: "
          f"noise-free, and Poisson noise at {args.photons:g} peak photons (the reference PSF's own reconstructions: "
          f"PSNR {m_ref['clean']['psnr_db']:.2f} / {m_ref['noisy']['psnr_db']:.2f} dB)")
    print("RL iter/matmul: one iteration as a multiple of a float32 4096² matmul, best of "
          f"{args.rounds} interleaved rounds; 'vs ref': ‖rec − rec(reference PSF)‖ / ‖rec(reference PSF)‖")
    print(f"{'threshold':>9} {'kernel':>6} {'per-depth kernels':>20} {'dropped':>8} {'RL iter/matmul':>14} "
          f"{'vs 1e-3':>7} {'clean PSNR':>10} {'vs ref':>8} {'noisy PSNR':>10} {'vs ref':>8}")
    for t, k, sizes, dropped, q in rows:
        print(f"{t:>9.0e} {k:>6} {str(sizes):>20} {dropped:>8.1e} {best[t]:>14.3f} {best[t] / base:>7.2f} "
              f"{q['clean'][0]:>10.3f} {q['clean'][2]:>8.1e} {q['noisy'][0]:>10.3f} {q['noisy'][2]:>8.1e}")

if __name__ == "__main__":
    main()
