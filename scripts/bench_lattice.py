"""Accuracy and speed of lenslet lattice calibration and rectification (lfdeconv.raw).

1. Calibration: white images rendered with a known non-integer pitch (12.3–20.7 px), angle
   (−2°…2°), offset, vignetting (corners at 50 %), Poisson noise and dead lenslets, square and
   hex (both orientations). Prints the pitch and angle errors, the RMS and largest error of the
   lenslet centres over the whole field, and the time of ``find_lattice`` as a multiple of a
   float64 FFT of the same image timed in the same run. Targets: centres ≤ 0.05 px RMS, angle
   ≤ 0.01°.
2. Rectification: a rotated, non-integer-pitch rendering rectified with spline orders 0–5,
   against the same pattern rendered directly on the rectified grid (error relative to the
   pattern's maximum), for a white image and for sharp light-field spots.
3. Memory: peak traced allocation of ``find_lattice`` and ``rectify`` on a 2048² frame, in units
   of the frame's float64 size.
4. The napari-LF vesicle white image (``examples/guv/``), if present.

    python scripts/bench_lattice.py                 # 1024² images
    python scripts/bench_lattice.py --size 512 --skip-memory
"""
from __future__ import annotations

import argparse
import time
import tracemalloc
from pathlib import Path

import numpy as np
import scipy.fft

from lfdeconv.raw.lattice import LensletLattice
from lfdeconv.raw.lattice_fit import find_lattice
from lfdeconv.raw.rectification import DEFAULT_ORDER, plan_rectification, rectify
from lfdeconv.raw.white import render_white_image

GUV = Path(__file__).resolve().parents[1] / "examples" / "guv" / "Radiometry_GUVExperim1.tif"


def best_of(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def calibration_table(size: int, repeats: int, rng: np.random.Generator) -> None:
    shape = (size, size)
    cases = [("square", p, a, "x") for p, a in ((12.3, -2.0), (15.38, 0.11), (17.9, 1.3), (20.7, 2.0))]
    cases += [("hex", p, a, "x") for p, a in ((12.3, 2.0), (15.38, -0.7), (20.7, -2.0))]
    cases += [("hex", 16.4, 1.1, "y")]
    img0 = np.zeros(shape)
    fft_s = best_of(lambda: scipy.fft.fft2(img0), 5)
    print(f"## calibration, {size}×{size} white images: vignetting 0.5 at the corners, "
          "2000 photons at a lenslet centre, 6 dead lenslets")
    print(f"reference: float64 FFT of the image {fft_s * 1e3:.1f} ms\n")
    print("| grid | pitch px | angle ° | rows | pitch err px (a₁, a₂) | angle err ° | centre RMS px | centre max px "
          "| lenslets (rejected) | fit residual px | find_lattice s | × FFT |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    worst_rms = worst_angle = 0.0
    for grid, pitch, angle, rows in cases:
        origin = (size / 2 + rng.uniform(-pitch, pitch), size / 2 + rng.uniform(-pitch, pitch))
        truth = LensletLattice.regular(grid, pitch, angle, origin, rows)
        white = render_white_image(shape, truth, vignetting=0.5, photons=2000.0, dead=6, rng=rng)
        fit = find_lattice(white, grid)
        seconds = best_of(lambda: find_lattice(white, grid), repeats)
        err = fit.distance_to(truth, shape)
        rms = float(np.sqrt(np.mean(err ** 2)))
        d_pitch = np.array(fit.pitch_px) - np.array(truth.pitch_px)
        d_angle = fit.angle_deg - truth.angle_deg
        worst_rms, worst_angle = max(worst_rms, rms), max(worst_angle, abs(d_angle))
        print(f"| {grid} | {pitch} | {angle} | {fit.rows_along} | {d_pitch[0]:+.1e}, {d_pitch[1]:+.1e} | {d_angle:+.1e} "
              f"| {rms:.4f} | {err.max():.4f} | {fit.n_lenslets} ({fit.n_rejected}) | {fit.residual_px:.3f} "
              f"| {seconds:.2f} | {seconds / fft_s:.0f} |")
    ok = worst_rms <= 0.05 and worst_angle <= 0.01
    print(f"\nworst centre RMS {worst_rms:.4f} px (target ≤ 0.05), worst angle error {worst_angle:.1e}° "
          f"(target ≤ 0.01): {'met' if ok else 'NOT met'}\n")


def sharp_spot(d: np.ndarray) -> np.ndarray:
    """A light-field spot of a point source: Gaussian of σ = 0.08 pitch (≈ 1.2 px at 15 px)."""
    return np.exp(-0.5 * (d / 0.08) ** 2)


def order_table(rng: np.random.Generator, repeats: int) -> None:
    print("## rectification: spline order vs error (rotated, non-integer-pitch rendering → rectified grid)\n")
    print("error = |rectified − pattern rendered on the rectified grid| / pattern max; "
          "time of one rectify of a 600² frame as a multiple of its FFT\n")
    print("| pattern | grid | raw pitch → N | order | RMS error | max error | × FFT |")
    print("|---|---|---|---|---|---|---|")
    shape = (600, 600)
    fft_s = best_of(lambda: scipy.fft.fft2(np.zeros(shape)), 5)
    for name, profile in (("white (pupil)", "pupil"), ("sharp spots σ=0.08 pitch", sharp_spot)):
        for grid, pitch, angle, n in (("square", 15.38, 0.9, 15), ("hex", 16.3, -1.4, 15)):
            lat = LensletLattice.regular(grid, pitch, angle, (301.7, 298.2))
            raw = render_white_image(shape, lat, profile=profile)
            plan = plan_rectification(shape, lat, n)
            n_y, n_x = plan.period
            ideal = LensletLattice(grid, ((n_y - 1) / 2, (n_x - 1) / 2),
                                   ((0.0, n_x), (n_y, 0.0)) if grid == "square" else ((0.0, n_x), (n_y / 2, n_x / 2)))
            expected = render_white_image(plan.output_shape, ideal, profile=profile)
            for order in range(6):
                out = rectify(raw, lat, n, order=order)
                err = np.abs(out - expected) / expected.max()
                seconds = best_of(lambda: rectify(raw, lat, n, order=order), repeats)
                mark = " (default)" if order == DEFAULT_ORDER else ""
                print(f"| {name} | {grid} | {pitch} → {n} | {order}{mark} | {np.sqrt(np.mean(err ** 2)):.2e} "
                      f"| {err.max():.2e} | {seconds / fft_s:.1f} |")
    print()


def memory_table(rng: np.random.Generator) -> None:
    shape = (2048, 2048)
    lat = LensletLattice.regular("square", 15.38, 0.4, (1024.3, 1023.1))
    white = render_white_image(shape, lat, vignetting=0.5, photons=2000.0, dead=10, rng=rng).astype(np.uint16)
    unit = 8 * white.size
    print("## memory on a 2048² uint16 frame (peak traced allocation / one float64 frame of 33.6 MB)\n")
    print("| call | seconds | × FFT | peak MB | peak / float64 frame |")
    print("|---|---|---|---|---|")
    fft_s = best_of(lambda: scipy.fft.fft2(white.astype(np.float64)), 3)
    for name, fn in (("find_lattice", lambda: find_lattice(white)),
                     (f"rectify (order {DEFAULT_ORDER})", lambda: rectify(white, lat, 15))):
        tracemalloc.start()
        t0 = time.perf_counter()
        fn()
        seconds = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        print(f"| {name} | {seconds:.2f} | {seconds / fft_s:.0f} | {peak / 1e6:.0f} | {peak / unit:.1f} |")
    print()


def real_data(repeats: int) -> None:
    if not GUV.exists():
        print(f"(no {GUV}; real-data check skipped)")
        return
    import tifffile

    white = tifffile.imread(GUV)
    fit = find_lattice(white)
    seconds = best_of(lambda: find_lattice(white), repeats)
    fft_s = best_of(lambda: scipy.fft.fft2(white.astype(np.float64)), 5)
    plan = plan_rectification(white.shape, fit, 15)
    print(f"## napari-LF vesicle white image {white.shape}\n")
    print(f"pitch (a₁ along x, a₂ along y) = ({fit.pitch_px[0]:.4f}, {fit.pitch_px[1]:.4f}) px, "
          f"angle {fit.angle_deg:+.4f}°, residual {fit.residual_px:.4f} px, "
          f"{fit.n_lenslets} lenslets used, {fit.n_rejected} rejected; "
          f"{len(fit.centers(white.shape))} centres in the frame, rectified at N = 15: {plan.n_periods} lenslets, "
          f"raw lenslet {plan.first_lenslet} → (0, 0); find_lattice {seconds:.2f} s = {seconds / fft_s:.0f} × FFT")
    print("(hand analysis: 28 × 28 lenslets, 15.410 (y) × 15.388 (x) px, rotated 0.11–0.12°)\n")


def reconstruction_table(rng: np.random.Generator, photons: float, iterations: int) -> None:
    """Effect of the spline order on a reconstruction, against the ideal rectified frame.

    The ``small`` optics (7 px lenslets) is simulated twice: at N = 7 (the model) and at
    N = 21 (the physics: each 7-px pixel is 3 × 3 of these). Point emitters on the N = 7 voxel
    grid go through the N = 21 PSF; that fine frame, binned 3 × 3, is the ideal rectified frame.
    A raw camera frame of pitch 7.7 px at 0.8° is the fine frame averaged over each raw pixel's
    footprint (4 × 4 samples). Both get Poisson noise, the raw frame is rectified back to N = 7
    with each spline order, and RL with the N = 7 PSF reconstructs every frame over the same
    lenslets.
    """
    import torch

    from lfdeconv import LightFieldProjector, RichardsonLucy
    from lfdeconv.reconstruct.metrics import volume_metrics
    from lfdeconv.simulate.phantom import make_phantom
    from lfdeconv.simulate import load_optics, simulate_psf
    from scipy import ndimage

    optics = load_optics("small")
    n, k = optics.period[1], 3
    depths = [-6.0, -3.0, 0.0, 3.0, 6.0]
    t0 = time.perf_counter()
    coarse = simulate_psf(optics, depths, support_threshold=1e-2).H
    fine = simulate_psf(optics.replace(pixel_um=optics.pixel_um / k), depths, support_threshold=1e-2).H
    sim_s = time.perf_counter() - t0
    lenslets = 16
    shape_c = (len(depths), n * lenslets, n * lenslets)
    truth = make_phantom("beads", shape_c, 40, rng, margin_px=8)
    g_fine = np.zeros((len(depths), k * shape_c[1], k * shape_c[2]))
    g_fine[:, k // 2::k, k // 2::k] = truth  # the same point emitters on the fine grid
    with torch.no_grad():
        f_fine = LightFieldProjector(fine)(torch.as_tensor(g_fine)).numpy()
    ideal = f_fine.reshape(shape_c[1], k, shape_c[2], k).sum(axis=(1, 3))

    # The raw frame: lenslet (i, j) of the raw lattice is fine lenslet (i + 1, j + 1).
    raw_pitch, angle = 7.7, 0.8
    lat = LensletLattice.regular("square", raw_pitch, angle, (5.3, 5.6))
    raw_shape = (112, 112)
    sub = (np.arange(4) + 0.5) / 4 - 0.5
    acc = np.zeros(raw_shape)
    ry, rx = np.mgrid[: raw_shape[0], : raw_shape[1]].astype(np.float64)
    inv = np.linalg.inv(lat.basis)
    for dy in sub:
        for dx in sub:
            st = np.stack([ry + dy - lat.origin_px[0], rx + dx - lat.origin_px[1]], axis=-1) @ inv.T
            fy = (k * n) * (st[..., 1] + 1) + (k * n - 1) / 2  # fine pixel coordinates
            fx = (k * n) * (st[..., 0] + 1) + (k * n - 1) / 2
            acc += ndimage.map_coordinates(f_fine, [fy, fx], order=1, mode="nearest")
    raw_mean = acc / sub.size ** 2  # fine-pixel intensity averaged over each raw pixel
    raw_area = (k * n / raw_pitch) ** 2  # fine pixels per raw pixel
    scale = photons / ideal.max()
    plan = plan_rectification(raw_shape, lat, n)
    (i0, j0), (ky, kx) = plan.first_lenslet, plan.n_periods
    rows = slice(n * (j0 + 1), n * (j0 + 1 + ky))
    cols = slice(n * (i0 + 1), n * (i0 + 1 + kx))
    truth_block = truth[:, rows, cols]
    projector = LightFieldProjector(coarse)

    def recon(data: np.ndarray) -> dict[str, float]:
        rl = RichardsonLucy(projector, max_iter=iterations)
        est = rl(torch.as_tensor(np.maximum(data, 0.0) / scale)).numpy()
        return volume_metrics(truth_block, est)

    print(f"## spline order and reconstruction ('small' optics, {lenslets}² lenslets, {len(depths)} depths, beads; "
          f"raw pitch {raw_pitch} px at {angle}°, rectified to N = {n}; {photons:g} photons at the brightest "
          f"pixel; RL {iterations} iterations; PSFs simulated in {sim_s:.0f} s)\n")
    print("| frame | noise | PSNR dB | SSIM | NRMSE | frame error vs ideal (RMS / max) |")
    print("|---|---|---|---|---|---|")
    ideal_block = ideal[rows, cols]
    noisy_ideal = rng.poisson(ideal_block * scale).astype(np.float64)
    noisy_raw = rng.poisson(raw_mean * raw_area * scale).astype(np.float64) / raw_area * k * k
    for noise, ideal_data in (("none", ideal_block * scale), ("Poisson", noisy_ideal)):
        m = recon(ideal_data)
        print(f"| ideal rectified (3 × 3 binned) | {noise} | {m['psnr_db']:.2f} | {m['ssim']:.3f} | {m['nrmse']:.3f} | — |")
        raw = raw_mean * k * k * scale if noise == "none" else noisy_raw
        for order in (0, 1, 3, 5):
            rect = rectify(raw, lat, n, order=order)
            m = recon(rect)
            d = (rect - ideal_block * scale) / (ideal_block.max() * scale)
            mark = " (default)" if order == DEFAULT_ORDER else ""
            print(f"| raw → rectify order {order}{mark} | {noise} | {m['psnr_db']:.2f} | {m['ssim']:.3f} "
                  f"| {m['nrmse']:.3f} | {np.sqrt(np.mean(d ** 2)):.2e} / {np.abs(d).max():.2e} |")
    print()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=1024, help="side of the rendered white images (px)")
    parser.add_argument("--repeats", type=int, default=2, help="best of this many timings")
    parser.add_argument("--skip-memory", action="store_true", help="skip the 2048² memory check")
    parser.add_argument("--reconstruction", action="store_true",
                        help="also measure the spline order's effect on a reconstruction (a few minutes)")
    parser.add_argument("--photons", type=float, default=1000.0, help="photons at the brightest pixel (reconstruction)")
    parser.add_argument("--iterations", type=int, default=30, help="RL iterations (reconstruction)")
    args = parser.parse_args()
    rng = np.random.default_rng(2021)
    calibration_table(args.size, args.repeats, rng)
    order_table(rng, args.repeats)
    if not args.skip_memory:
        memory_table(rng)
    real_data(args.repeats)
    if args.reconstruction:
        reconstruction_table(rng, args.photons, args.iterations)


if __name__ == "__main__":
    main()
