"""Measure the speed/accuracy trade of lfdeconv's reconstruction choices on a scene with ground truth.

A known volume of beads and filaments at a few depths is imaged through a simulated light-field
PSF (``configs/optics/small.yaml``) with Poisson noise at ``--photons`` (peak expected counts)
over a background. Every method reconstructs the same image; PSNR and SSIM against the truth
are recorded as functions of iteration and of seconds (metric time excluded).

Methods: RL, accelerated RL, gradient descent with Adam and with L-BFGS, float32 against
float64, kernels cropped at a relative threshold against full kernels, and all depths against
the scene's depths only. Two further tables show how time and memory scale with the modelled
depths and with the kernel-crop threshold (and that threshold's error).

    python scripts/tradeoff.py                      # writes out/tradeoff/{tradeoff.md,tradeoff.png,tradeoff.json}
    python scripts/tradeoff.py --iterations 60 --out /tmp/t
    python scripts/tradeoff.py --replot out/tradeoff/tradeoff.json   # redraw tradeoff.png only, from saved numbers
                                                    # (an earlier run's; without it the script says so, exit 2)
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

import lfdeconv
from lfdeconv.viz.figures import tradeoff_figure
from lfdeconv.reconstruct.metrics import volume_metrics
from lfdeconv.simulate.phantom import make_phantom
from lfdeconv.reconstruct import RichardsonLucy
from lfdeconv.reconstruct.gradient import GradientReconstruction
from lfdeconv.projector.scene import Scene
from lfdeconv.simulate import simulate_psf

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_JSON = ROOT / "out" / "tradeoff" / "tradeoff.json"


class Recorder:
    """Collects (iteration, seconds, PSNR, SSIM) every ``every`` iterations; excludes its own time."""

    def __init__(self, truth: np.ndarray, every: int, embed=None):
        self.truth, self.every, self.embed = truth, every, embed
        self.rows: list[tuple[int, float, float, float]] = []
        self.overhead = 0.0
        self.t0 = time.perf_counter()

    def __call__(self, k: int, volume: torch.Tensor, force: bool = False) -> None:
        if (k + 1) % self.every and not force:
            return
        t = time.perf_counter()
        vol = volume.detach().double().cpu().numpy()
        if self.embed is not None:
            vol = self.embed(vol)
        m = volume_metrics(self.truth, vol)
        elapsed = t - self.t0 - self.overhead
        self.rows.append((k + 1, elapsed, m["psnr_db"], m["ssim"]))
        self.overhead += time.perf_counter() - t


def run_rl(P, f, truth, iters, every, accelerate=False, embed=None):
    rec = Recorder(truth, every, embed)
    rl = RichardsonLucy(P, max_iter=iters, accelerate=accelerate)
    rec.t0 = time.perf_counter()
    vol = rl(f.to(P.dtype), callback=lambda k, v, s: rec(k, v))
    return rec, vol


def run_gradient(P, f, truth, steps, every, optimizer, lr, options=None):
    rec = Recorder(truth, every)
    rec.t0 = time.perf_counter()
    model = GradientReconstruction(P, f.to(P.dtype))  # default: exp parametrization
    model.fit(steps, optimizer, lr=lr, optimizer_options=options, callback=lambda k, loss, m: rec(k, m.volume()))
    return rec, model.volume().detach()


def weight_mb(P) -> float:
    return (P.weight_forward.numel() + P.weight_back.numel()) * P.weight_forward.element_size() / 1e6


def parse_args() -> argparse.Namespace:
    """The command line (see the module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--iterations", type=int, default=100, help="RL iterations / Adam steps (L-BFGS gets a fifth)")
    ap.add_argument("--photons", type=float, default=200.0, help="peak expected counts of the noiseless image")
    ap.add_argument("--background", type=float, default=2.0, help="background counts per pixel")
    ap.add_argument("--lenslets", type=int, default=15, help="image size in lenslets per axis")
    ap.add_argument("--crop", type=float, default=1e-2, help="kernel-crop threshold of the 'cropped' method")
    ap.add_argument("--every", type=int, default=5, help="evaluate metrics every N iterations")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "tradeoff")
    ap.add_argument("--replot", type=Path, nargs="?", const=DEFAULT_JSON, default=None, metavar="JSON",
                    help="measure nothing: redraw tradeoff.png into --out from a tradeoff.json an earlier run of "
                         f"this script wrote (default {DEFAULT_JSON.relative_to(ROOT)})")
    return ap.parse_args()


def replot(saved_json: Path, out: Path) -> None:
    """Redraw ``out/tradeoff.png`` from an earlier run's ``tradeoff.json``; a missing file is one line, exit 2."""
    if not saved_json.is_file():
        print(f"tradeoff.py --replot: {saved_json} is missing; a run that measures writes it: "
              f"python scripts/tradeoff.py --out {saved_json.parent}", file=sys.stderr)
        raise SystemExit(2)
    saved = json.loads(saved_json.read_text())
    out.mkdir(parents=True, exist_ok=True)
    tradeoff_figure(saved["curves"], out / "tradeoff.png", overwrite=True, title=saved.get("title", ""))
    print(f"wrote {out / 'tradeoff.png'} from {saved_json}")


def scaling_tables(H, f, truth, truth_unit, clean, background: float, it: int) -> tuple[list, list]:
    """Time and memory against the modelled depths, and the kernel-crop threshold's error (two lists of rows)."""
    n_z = H.shape[0]
    scaling = []
    for depth_set in ([3], [2, 3, 4], [1, 2, 3, 4, 5], list(range(n_z))):
        P_s, _ = Scene(depths=depth_set, background=background).build_projector(H, torch.float32)
        rl = RichardsonLucy(P_s, max_iter=10)
        rl(f.float())  # warm-up incl. sensitivity
        t = time.perf_counter(); rl(f.float()); dt = (time.perf_counter() - t) / 10
        scaling.append((len(depth_set), dt, weight_mb(P_s)))
    crops = []
    for thr in (0.0, 1e-3, 1e-2, 3e-2, 1e-1):
        P_c, rep = Scene(background=background, kernel_threshold=thr).build_projector(H, torch.float32)
        rl = RichardsonLucy(P_c, max_iter=it)
        t = time.perf_counter(); vol = rl(f.float()); dt = (time.perf_counter() - t) / it
        m = volume_metrics(truth, vol.double().numpy())
        model_err = float((P_c.forward_project(torch.from_numpy(truth_unit).float()) - clean.float()).abs().max() / clean.max())
        crops.append((thr, rep.kernel_after, rep.max_dropped_energy, model_err, dt, m["psnr_db"], weight_mb(P_c)))
    return scaling, crops


def main() -> None:
    args = parse_args()
    if args.replot is not None:
        replot(args.replot, args.out)
        return
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)

    depths_um = [-9.0, -6.0, -3.0, 0.0, 3.0, 6.0, 9.0]
    scene_depths = [1, 3, 5]  # the planes that hold objects
    t0 = time.perf_counter()
    sim = simulate_psf(ROOT / "configs" / "optics" / "small.yaml", depths_um)
    t_sim = time.perf_counter() - t0
    H = sim.H.double()
    n_z, n_y, n_x, n_t, n_s = H.shape
    Y = X = args.lenslets * n_y
    truth_unit = make_phantom("beads+filaments", (n_z, Y, X), 16, rng, depths=scene_depths)
    P64 = lfdeconv.LightFieldProjector(H, background=args.background)
    clean = P64.forward_project(torch.from_numpy(truth_unit))
    flux = args.photons / float(clean.max())
    truth = truth_unit * flux
    expected = clean * flux + args.background
    f = torch.poisson(expected, generator=torch.Generator().manual_seed(args.seed))
    print(f"PSF {tuple(H.shape)} simulated in {t_sim:.2f} s; image {Y}×{X}, {args.photons:g} peak photons, "
          f"background {args.background:g}; objects at depths {[depths_um[d] for d in scene_depths]} µm")

    it, ev = args.iterations, args.every
    P32 = lfdeconv.LightFieldProjector(H.float(), background=args.background)
    results: dict[str, Recorder] = {}
    finals: dict[str, np.ndarray] = {}
    notes: dict[str, str] = {}

    results["RL float32"], v = run_rl(P32, f, truth, it, ev); finals["RL float32"] = v.double().numpy()
    results["RL float64"], v = run_rl(P64, f, truth, it, ev); finals["RL float64"] = v.numpy()
    results["RL accelerated float32"], _ = run_rl(P32, f, truth, it, ev, accelerate=True)
    P_crop, crop = Scene(background=args.background, kernel_threshold=args.crop).build_projector(H, torch.float32)
    results[f"RL float32, kernels cropped at {args.crop:g}"], _ = run_rl(P_crop, f, truth, it, ev)
    notes[f"RL float32, kernels cropped at {args.crop:g}"] = (
        f"kernel {crop.kernel_before} → {crop.kernel_after}, drops ≤ {100 * crop.max_dropped_energy:.2f}% of each depth's energy")
    scene = Scene(depths=scene_depths, background=args.background)
    P_scene, _ = scene.build_projector(H, torch.float32)
    embed = lambda vol: scene.embed_volume(torch.from_numpy(vol), n_z, (Y, X)).numpy()
    results["RL float32, scene depths only"], _ = run_rl(P_scene, f, truth, it, ev, embed=embed)
    notes["RL float32, scene depths only"] = f"{len(scene_depths)} of {n_z} depths modelled"
    results["Adam float32"], _ = run_gradient(P32, f, truth, it, ev, "adam", None)
    lbfgs_steps = max(1, it // 5)
    results["L-BFGS float32"], _ = run_gradient(P32, f, truth, lbfgs_steps, max(1, ev // 5), "lbfgs", 1.0, {"max_iter": 5, "history_size": 10})
    notes["L-BFGS float32"] = f"{lbfgs_steps} steps of ≤ 5 iterations each"
    diff64 = float(np.abs(finals["RL float32"] - finals["RL float64"]).max() / np.abs(finals["RL float64"]).max())

    # -- scaling with what is modelled -----------------------------------------------------------
    scaling, crops = scaling_tables(H, f, truth, truth_unit, clean, args.background, it)

    # -- report ----------------------------------------------------------------------------------
    args.out.mkdir(parents=True, exist_ok=True)
    lines = [
        f"Scene: PSF {tuple(H.shape)} (small preset, depths {depths_um[0]:g}…{depths_um[-1]:g} µm), image {Y}×{X}, "
        f"{args.photons:g} peak photons + background {args.background:g}, seed {args.seed}.",
        "",
        "| method | iterations | seconds | s / iteration | final PSNR dB | final SSIM | best PSNR dB (at s) | note |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, rec in results.items():
        k, s, p, q = rec.rows[-1]
        best = max(rec.rows, key=lambda r: r[2])
        lines.append(f"| {name} | {k} | {s:.2f} | {s / k:.4f} | {p:.2f} | {q:.3f} | {best[2]:.2f} ({best[1]:.2f}) | {notes.get(name, '')} |")
    lines += ["", f"float32 vs float64 RL after {it} iterations: max relative difference of the volumes {diff64:.2e}.", "",
              "Scaling with the modelled depths (RL, float32):", "",
              "| depths modelled | s / iteration | projector weights MB |", "|---|---|---|"]
    lines += [f"| {n} | {dt:.4f} | {mb:.1f} |" for n, dt, mb in scaling]
    lines += ["", f"Kernel-crop threshold (RL float32, {it} iterations):", "",
              "| threshold | kernel | max energy dropped per depth | max model error / peak | s / iteration | final PSNR dB | weights MB |",
              "|---|---|---|---|---|---|---|"]
    lines += [f"| {thr:g} | {k[0]}×{k[1]} | {100 * d:.3f}% | {e:.2e} | {dt:.4f} | {p:.2f} | {mb:.1f} |" for thr, k, d, e, dt, p, mb in crops]
    report = "\n".join(lines)
    title = f"Speed/accuracy on a simulated scene ({Y}×{X} image, {n_z} depths, {args.photons:g} photons)"
    print(report)
    (args.out / "tradeoff.md").write_text(report + "\n")
    (args.out / "tradeoff.json").write_text(json.dumps(
        {"curves": {n: r.rows for n, r in results.items()}, "scaling": scaling, "crops": crops, "float32_vs_64": diff64,
         "title": title}, indent=1))

    tradeoff_figure({n: r.rows for n, r in results.items()}, args.out / "tradeoff.png", overwrite=True, title=title)
    print(f"wrote {args.out / 'tradeoff.md'}, {args.out / 'tradeoff.png'}, {args.out / 'tradeoff.json'}")


if __name__ == "__main__":
    main()
