"""Depth-adaptive lateral grids against uniform ones, against a ground truth.

The vesicle optics (60× / 1.2 water, rectified to 8-pixel lenslets, 0.208 µm pixels in the sample),
a 128 × 128 image (16 × 16 lenslets) and 11 reconstruction depths −5 … 5 µm. Each scene
(:mod:`lfdeconv.simulate.scenes`: a shell of 5 µm radius centred on the native plane, and beads) is
rendered in µm on a finer model than any reconstruction's: 22 planes 0.5 µm apart (at z ± 0.25 µm of
each reconstruction depth, so none coincides with one), on the pixel grid, imaged with the one-grid
PSF of those 22 depths simulated with a 10× smaller support threshold (1e-4: the kernels barely
truncated). Poisson noise at ``--photons`` in the brightest
pixel over a background of ``--background`` photons (known to the model). Every method runs
Richardson–Lucy for ``--iterations`` on the 11 depths:

* uniform grids of s = 8 (the pixels), 4, 3, 2 voxels per lenslet;
* adaptive grids :func:`lfdeconv.simulate.voxel_rule.adaptive_voxels` with ``minimum`` 1, 2, 3
  (``oversample`` 1), each group's PSF simulated on its own grid.

Each volume is compared on the pixel grid (uniform: :func:`~lfdeconv.core.voxel_grid.expand_to_pixels`,
adaptive: :meth:`~lfdeconv.projector.adaptive.AdaptiveGridProjector.to_stack`) with the scene rendered
on the 11 depths (1 µm planes): Pearson overall and per plane, the share of the native plane's power at
lenslet harmonics (:func:`lfdeconv.reconstruct.metrics.harmonic_share`), and the seconds per iteration
(the fastest of the run's iterations) as a ratio to s = 8, all in one process.

    python scripts/bench_adaptive.py            # table to stdout; docs/adaptive_grid.{json,png}
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from lfdeconv import LightFieldProjector
from lfdeconv.core.voxel_grid import expand_to_pixels
from lfdeconv.projector.adaptive import adaptive_projector, group_depths
from lfdeconv.projector.scene import crop_kernels
from lfdeconv.raw.sensor import rectified_optics
from lfdeconv.reconstruct import RichardsonLucy
from lfdeconv.reconstruct.metrics import harmonic_share, pearson, plane_correlations
from lfdeconv.simulate import simulate_psf
from lfdeconv.simulate.scenes import VolumeGrid, make_scene
from lfdeconv.simulate.voxel_rule import adaptive_voxels

ROOT = Path(__file__).resolve().parents[1]
DEPTHS = [float(z) for z in range(-5, 6)]
NATIVE = [DEPTHS.index(z) for z in (-1.0, 0.0, 1.0)]


def _scenes(extent) -> dict:
    return {"shell": make_scene("shell", extent, center_um=(0.0, 0.0, 0.0), radius_um=5.0, thickness_um=0.5),
            "beads": make_scene("beads", extent, np.random.default_rng(3), count=40)}


def _methods(optics, minimums) -> list[tuple[str, list[int]]]:
    N = optics.period[1]
    uniform = [(f"uniform s = {s}", [s] * len(DEPTHS)) for s in (N, 4, 3, 2)]
    return uniform + [(f"adaptive, min {m}", adaptive_voxels(optics, DEPTHS, minimum=m)) for m in minimums]


def _psfs(optics, voxels: set[int], dtype) -> dict[int, tuple[torch.Tensor, float]]:
    """Per s, the PSF of every depth on that grid and the seconds its simulation took."""
    out = {}
    for s in sorted(voxels, reverse=True):
        t0 = time.perf_counter()
        psf = simulate_psf(optics, DEPTHS, voxels_per_lenslet=s, dtype=dtype)
        out[s] = (psf.H, time.perf_counter() - t0)
        print(f"  PSF s = {s}: {tuple(psf.H.shape)} in {out[s][1]:.1f} s", flush=True)
    return out


def _projector(voxels: list[int], psfs, period, background: float):
    groups = group_depths(voxels)
    if len(groups) == 1:
        return LightFieldProjector(psfs[voxels[0]][0], lenslet_period=period, background=background)
    Hs = [crop_kernels(psfs[s[1]][0][idx], 0.0)[0] for s, idx in groups]  # only the group's depths, exact crop
    return adaptive_projector(Hs, [idx for _, idx in groups], period, background=background)


def _on_pixels(P, volume: torch.Tensor, image_shape) -> np.ndarray:
    if isinstance(P, LightFieldProjector):
        return expand_to_pixels(volume, P.grid, image_shape).double().numpy()
    return P.to_stack(volume, image_shape).double().numpy()


def _run(P, image, iterations: int) -> tuple[torch.Tensor, float, float]:
    rl = RichardsonLucy(P, max_iter=iterations)
    t0 = time.perf_counter()
    volume = rl(image)
    total = time.perf_counter() - t0
    stamps = [0.0] + list(rl.history.seconds)
    return volume, min(b - a for a, b in zip(stamps, stamps[1:])), total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--photons", type=float, default=300.0)
    ap.add_argument("--background", type=float, default=10.0)
    ap.add_argument("--minimums", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--out", default=str(ROOT / "docs" / "adaptive_grid"))
    args = ap.parse_args()
    torch.manual_seed(0)
    dtype = torch.float32
    optics = rectified_optics(ROOT / "configs" / "optics" / "guv_60x_na12.yaml", 8)
    period, px = optics.period, optics.voxel_pitch_um
    shape = (args.size, args.size)
    fine = VolumeGrid.regular((2 * len(DEPTHS), *shape), (0.5, *px))
    coarse = VolumeGrid.regular((len(DEPTHS), *shape), (1.0, *px))
    fine_depths = [float(z) for z in fine.centres_um(0)]
    print(f"truth PSF ({len(fine_depths)} depths, support threshold 1e-4)...", flush=True)
    P_true = LightFieldProjector(simulate_psf(optics, fine_depths, support_threshold=1e-4, dtype=dtype).H)
    methods = _methods(optics, args.minimums)
    print("reconstruction PSFs...", flush=True)
    psfs = _psfs(optics, {s for _, v in methods for s in v}, dtype)
    rows, planes, images = [], {}, {}
    for name, scene in _scenes(fine.extent_um).items():
        with torch.no_grad():
            clean = P_true.forward_project(torch.from_numpy(scene.render(fine)).to(dtype))
        scale = args.photons / float(clean.max())
        image = torch.poisson((clean * scale + args.background).double(),
                              generator=torch.Generator().manual_seed(1)).to(dtype)
        truth = scene.render(coarse)
        images[name] = {"truth": truth[DEPTHS.index(0.0)]}
        for label, voxels in methods:
            P = _projector(voxels, psfs, period, args.background)
            volume, per_it, total = _run(P, image, args.iterations)
            est = _on_pixels(P, volume, shape)
            corr = plane_correlations(truth, est)
            rows.append({"scene": name, "method": label, "voxels": voxels, "pearson": pearson(truth, est),
                         "pearson_native": [float(corr[k]) for k in NATIVE],
                         "harmonic_share_z0": harmonic_share(est[DEPTHS.index(0.0)], period),
                         "s_per_iteration": per_it, "rl_s": total, "voxels_total": int(volume.numel())})
            planes[(name, label)] = [float(c) for c in corr]
            images[name][label] = est[DEPTHS.index(0.0)]
            r = rows[-1]
            print(f"{name:6s} {label:18s} Pearson {r['pearson']:.3f}, native {np.round(r['pearson_native'], 3)}, "
                  f"harmonics z=0 {r['harmonic_share_z0']:.3f}, {per_it:.4f} s/it", flush=True)
    _report(rows, args, optics, methods, psfs)
    _figure(Path(args.out).with_suffix(".png"), rows, planes, images, methods)
    Path(args.out).with_suffix(".json").write_text(json.dumps(
        {"rows": rows, "depths_um": DEPTHS, "planes": {f"{k[0]} / {k[1]}": v for k, v in planes.items()},
         "psf_seconds": {str(s): t for s, (_, t) in psfs.items()}, "args": vars(args)}, indent=1))
    print(f"\nwrote {Path(args.out).with_suffix('.json')} and {Path(args.out).with_suffix('.png')}")


def _report(rows, args, optics, methods, psfs) -> None:
    ref = {r["scene"]: r["s_per_iteration"] for r in rows if r["method"] == methods[0][0]}
    print(f"\n{args.size}² image, {args.photons:g} photons peak + {args.background:g} background, RL {args.iterations} "
          f"iterations, float32; depths {DEPTHS[0]:g} … {DEPTHS[-1]:g} µm; native planes −1, 0, 1 µm.\n")
    print("| scene | grid | s per depth (−5 … 5 µm) | voxels | Pearson | Pearson at −1 / 0 / 1 µm | harmonic share z = 0 "
          "| time per iteration vs s = 8 |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        native = " / ".join(f"{c:.3f}" for c in r["pearson_native"])
        print(f"| {r['scene']} | {r['method']} | {' '.join(map(str, r['voxels']))} | {r['voxels_total']} | "
              f"{r['pearson']:.3f} | {native} | {r['harmonic_share_z0']:.3f} | "
              f"{r['s_per_iteration'] / ref[r['scene']]:.2f} |")


def _figure(path: Path, rows, planes, images, methods) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [methods[0][0], "uniform s = 3"] + [m for m, _ in methods if m.startswith("adaptive, min 2")]
    fig, axes = plt.subplots(1, 2 + len(shown), figsize=(3.2 * (2 + len(shown)), 3.3))
    for label, _ in methods:
        axes[0].plot(DEPTHS, planes[("shell", label)], marker="o" if label.startswith("adaptive") else ".",
                     ls="-" if label.startswith("adaptive") else "--", label=label)
    axes[0].set_xlabel("depth (µm)")
    axes[0].set_ylabel("Pearson vs truth, per plane")
    axes[0].set_title("shell")
    axes[0].legend(fontsize=6)
    axes[0].grid(alpha=0.3)
    for ax, label in zip(axes[1:], ["truth"] + shown):
        ax.imshow(images["shell"][label], cmap="magma")
        ax.set_title(f"z = 0: {label}", fontsize=8)
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
