"""The lateral voxel grid trade: s voxels per lenslet, with and without the anti-aliasing filter.

One simulated scene (the demo's: ``small`` optics, 7-pixel lenslets, depths −6…6 µm, a 63 × 63
image of beads plus a thin ring at the native focal plane, Poisson noise) is imaged once with the
one-grid PSF (s = 7). It is then reconstructed with Richardson–Lucy on grids of s ∈ {1, 3, 5, 7}
voxels per lenslet (PSFs simulated for each grid), with and without the depth-dependent
anti-aliasing filter. Each coarse volume is compared with the truth on the pixel grid
(:func:`lfdeconv.core.voxel_grid.expand_to_pixels`). Reports PSNR/SSIM, the native plane's correlation
with the truth, seconds per iteration and its ratio to s = 7 in the same run, the simulation time,
and the memory of ``H`` and of the projector's weights. Seconds per iteration are the fastest
iteration of each run (robust to other jobs on a shared machine).

    python scripts/voxel_grid_tradeoff.py                       # table to stdout, docs/voxel_grid_tradeoff.{json,png}
    python scripts/voxel_grid_tradeoff.py --iterations 60 --voxels 1 2 3 4 5 6 7
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from lfdeconv import LightFieldProjector
from lfdeconv.reconstruct.antialias import widths_for_optics
from lfdeconv.reconstruct.metrics import volume_metrics
from lfdeconv.simulate.phantom import make_phantom
from lfdeconv.reconstruct import RichardsonLucy
from lfdeconv.simulate import load_optics, simulate_psf
from lfdeconv.core.voxel_grid import expand_to_pixels

ROOT = Path(__file__).resolve().parents[1]


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a - a.mean(), b - b.mean()
    d = float(np.linalg.norm(a) * np.linalg.norm(b))
    return float((a * b).sum() / d) if d else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--voxels", type=int, nargs="+", default=[1, 3, 5, 7])
    ap.add_argument("--iterations", type=int, default=40)
    ap.add_argument("--size", type=int, default=63)
    ap.add_argument("--photons", type=float, default=300.0)
    ap.add_argument("--out", default=str(ROOT / "docs" / "voxel_grid_tradeoff"))
    args = ap.parse_args()
    torch.manual_seed(0)
    optics = load_optics("small")
    N = optics.period[1]
    depths = [-6.0, -3.0, 0.0, 3.0, 6.0]
    native_z = depths.index(0.0)
    dtype = torch.float32
    Y = X = args.size

    t0 = time.perf_counter()
    native = simulate_psf(optics, depths, support_threshold=1e-2, dtype=dtype)
    t_sim_native = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    truth = make_phantom("beads", (len(depths), Y, X), 12, rng)
    yy, xx = np.mgrid[:Y, :X]
    r = np.hypot(yy - Y / 2 + 0.3, xx - X / 2 - 0.2)
    truth[native_z] = np.maximum(truth[native_z], np.exp(-((r - Y / 4) ** 2) / (2 * 1.2**2)))  # a ring at z = 0
    P_true = LightFieldProjector(native.H, background=2.0)
    with torch.no_grad():
        clean = P_true.forward_project(torch.from_numpy(truth).to(dtype))
    scale = args.photons / float(clean.max())
    truth_ph = truth * scale
    image = torch.poisson((clean * scale + 2.0).double(), generator=torch.Generator().manual_seed(1)).to(dtype)

    rows = []
    for s in args.voxels:
        t0 = time.perf_counter()
        psf = native if s == N else simulate_psf(optics, depths, support_threshold=1e-2, dtype=dtype, voxels_per_lenslet=s)
        t_sim = t_sim_native if s == N else time.perf_counter() - t0
        P = LightFieldProjector(psf.H, background=2.0, lenslet_period=optics.period)
        h_mb = psf.H.numel() * psf.H.element_size() / 1e6
        w_mb = (P.weight_forward.numel() + P.weight_back.numel()) * P.weight_forward.element_size() / 1e6
        widths = widths_for_optics(optics, depths, psf.voxel_um)
        for antialias in (False, True):
            rl = RichardsonLucy(P, max_iter=args.iterations, antialias=antialias,
                                antialias_widths=widths if antialias else None)
            est = rl(image)
            # the fastest iteration: robust to other jobs on a shared machine
            stamps = [0.0] + list(rl.history.seconds)
            per_iteration = min(b - a for a, b in zip(stamps, stamps[1:]))
            on_pixels = expand_to_pixels(est, P.grid, (Y, X)).double().numpy()
            m = volume_metrics(truth_ph, on_pixels)
            rows.append({
                "s": s, "antialias": antialias, "volume": list(est.shape), "voxel_um": psf.voxel_um[1],
                "psnr_db": m["psnr_db"], "ssim": m["ssim"], "native_plane_corr": _corr(on_pixels[native_z], truth_ph[native_z]),
                "s_per_iteration": per_iteration, "simulate_s": t_sim, "computed_classes": psf.computed_classes,
                "H_MB": h_mb, "weights_MB": w_mb, "final_nll": rl.history.final_nll,
                "filter_widths_native_plane": widths[native_z][1],
            })
            print(f"s={s} antialias={antialias}: PSNR {m['psnr_db']:.2f} dB, SSIM {m['ssim']:.3f}, "
                  f"native-plane corr {rows[-1]['native_plane_corr']:.3f}, {per_iteration:.4f} s/it", flush=True)
    ref = {r["antialias"]: r["s_per_iteration"] for r in rows if r["s"] == N}
    print(f"\nScene: small optics ({N}-pixel lenslets), depths {depths} µm, image {Y}×{X}, {args.photons:g} peak photons + "
          f"background 2, RL {args.iterations} iterations, float32; native PSF simulated in {t_sim_native:.1f} s.\n")
    print("| s (voxels per lenslet) | voxel µm | filter | PSNR dB | SSIM | native-plane correlation | s / iteration | "
          "speed-up vs s = N | simulate s (classes computed) | H MB | weights MB |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        speed = ref.get(r["antialias"], float("nan")) / r["s_per_iteration"]
        print(f"| {r['s']} | {r['voxel_um']:.3f} | {'on' if r['antialias'] else 'off'} | {r['psnr_db']:.2f} | {r['ssim']:.3f} | "
              f"{r['native_plane_corr']:.3f} | {r['s_per_iteration']:.4f} | {speed:.1f}× | {r['simulate_s']:.1f} ({r['computed_classes']}) | "
              f"{r['H_MB']:.1f} | {r['weights_MB']:.1f} |")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps({"rows": rows, "iterations": args.iterations, "depths_um": depths}, indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    for antialias, marker in ((False, "o"), (True, "s")):
        sel = [r for r in rows if r["antialias"] == antialias]
        label = "filter on" if antialias else "filter off"
        axes[0].plot([r["s_per_iteration"] for r in sel], [r["psnr_db"] for r in sel], marker=marker, label=label)
        for r in sel:
            axes[0].annotate(f"s={r['s']}", (r["s_per_iteration"], r["psnr_db"]), fontsize=8)
        axes[1].plot([r["s"] for r in sel], [r["native_plane_corr"] for r in sel], marker=marker, label=label)
    axes[0].set_xscale("log")
    axes[0].set_xlabel("seconds per RL iteration")
    axes[0].set_ylabel("PSNR (dB)")
    axes[1].set_xlabel("voxels per lenslet s")
    axes[1].set_ylabel("native-plane correlation")
    for a in axes:
        a.legend()
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=110)
    print(f"\nwrote {out.with_suffix('.json')} and {out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
