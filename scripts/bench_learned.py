"""Learned reconstruction against Richardson–Lucy: held-out demo scenes (with truth) and the real vesicle (without).

On the demo geometry (configs/demo.yaml: the `small` optics, 5 depths, 63 x 63 px) it compares

- RL at 40 iterations (what `lfdeconv demo` runs) and at its best iteration count per scene (an
  oracle: the count is picked with the truth, so no real run can reach it),
- the unrolled network (:class:`UnrolledRL`, ``--model`` or trained here) and
- the direct baseline (:class:`DirectUNet`, ``--direct-model`` or trained here with the same budget),

on two sets of held-out scenes: ``fine`` (random scenes of every kind drawn on a depth grid 3x finer
and imaged with a PSF simulated there: no inverse crime) and ``demo`` (the demo's own bead phantom at
other seeds, imaged by the run's projector, as `lfdeconv demo` does). Figures: NRMSE, PSNR, SSIM
against the truth; the native-plane artifact figures (lenslet-periodic share of the z = 0 plane, and
that plane's share of the volume's light, each beside the truth's); the reconstruction time as a
ratio to RL-40's, timed interleaved in this process.

On the vesicle (examples/guv, prepared and modelled as `lfdeconv run configs/guv_experimental.yaml`
does) there is no truth and no network trained for its PSF: an untrained UnrolledRL (K RL steps) is
fine-tuned on the frame itself (self-supervised Poisson likelihood + TV) and compared with RL at the
config's 15 iterations by the Poisson deviance per pixel and the artifact figures.

    python scripts/bench_learned.py --quick                  # seconds: tiny training, 1 scene, no vesicle
    python scripts/bench_learned.py --model runs/train_demo/model.pt --train-steps 300 --out /tmp/bench_learned
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from lfdeconv.reconstruct.learned.dataset import SceneConfig, SceneDataset, evaluation_dataset  # noqa: E402
from lfdeconv.reconstruct.learned.model_file import load_model  # noqa: E402
from lfdeconv.reconstruct.learned.models import DirectUNet, UnrolledRL  # noqa: E402
from lfdeconv.reconstruct.learned.selfsupervised import finetune, poisson_deviance  # noqa: E402
from lfdeconv.reconstruct.learned.training import train  # noqa: E402
from lfdeconv.reconstruct.metrics import volume_metrics  # noqa: E402
from lfdeconv.reconstruct.richardson_lucy import RichardsonLucy  # noqa: E402

DEMO_DEPTHS = [-6.0, -3.0, 0.0, 3.0, 6.0]


def run_context(config: Path, overrides: tuple[str, ...] = ()):
    """A run's context for ``config`` (no outputs written): what `lfdeconv run` builds before reconstructing."""
    from lfdeconv.config.run_config import load_config
    from lfdeconv.pipeline.context import OutputPlan, RunContext
    from lfdeconv.pipeline.engine import EngineOptions
    from lfdeconv.pipeline.inputs import plan_frames

    cfg = load_config(config, overrides)
    return RunContext(cfg, torch.device("cpu"), plan_frames(cfg), OutputPlan(Path("/tmp"), [], {}), EngineOptions(), quiet=True)


def demo_projector():
    """The demo run's projector (no background: each scene brings its own) and its PSF."""
    from lfdeconv.pipeline.model import build_run_projector
    from lfdeconv.pipeline.psf_source import checked_psf

    ctx = run_context(REPO / "configs" / "demo.yaml")
    psf = checked_psf(ctx)
    return build_run_projector(ctx, psf)[1], psf


def demo_scene(projector, seed: int, size: int = 63):
    """The demo's synthetic data at ``seed`` (12 beads, 300 photons at the brightest pixel, offset 2), as the run draws it."""
    from lfdeconv.simulate.phantom import make_phantom

    rng = np.random.default_rng(seed)
    g = make_phantom("beads", projector.volume_shape((size, size)), 12, rng)
    with torch.no_grad():
        clean = projector.forward_project(torch.from_numpy(g).to(projector.dtype), image_shape=(size, size))
    scale = 300.0 / float(clean.max())
    image = torch.poisson((clean * scale + 2.0).double(), generator=torch.Generator().manual_seed(seed))
    return image.to(projector.dtype), torch.from_numpy(g * scale).to(projector.dtype), torch.tensor(2.0, dtype=projector.dtype)


def lenslet_periodic_share(plane: np.ndarray, period: tuple[int, int]) -> float:
    """Share of a plane's variance in its lenslet-periodic part (the mean pattern of one lenslet cell, tiled).

    Crops to whole lenslets. 0 for a plane with no structure tied to the lenslet grid; RL's
    native-plane grid artifacts raise it.
    """
    n_y, n_x = period
    Y, X = (plane.shape[0] // n_y) * n_y, (plane.shape[1] // n_x) * n_x
    p = plane[:Y, :X] - plane[:Y, :X].mean()
    cells = p.reshape(Y // n_y, n_y, X // n_x, n_x)
    pattern = cells.mean(axis=(0, 2))
    total = float((p**2).sum())
    return float((pattern**2).sum() * (Y // n_y) * (X // n_x) / total) if total > 0 else 0.0


def artifact_figures(volume: np.ndarray, native: int, period: tuple[int, int]) -> dict[str, float]:
    """The native plane's lenslet-periodic share and its share of the volume's light."""
    total = float(volume.sum())
    return {"native_periodic": lenslet_periodic_share(volume[native], period),
            "native_light": float(volume[native].sum() / total) if total > 0 else 0.0}


def rl_curve(projector, image, truth, background, max_iter: int) -> tuple[list[float], np.ndarray, np.ndarray]:
    """NRMSE after every RL iteration up to ``max_iter``; the volumes at 40 iterations and at the best count."""
    projector.set_background(float(background))
    truth_np, errors, kept = truth.numpy().astype(np.float64), [], {}
    best = [np.inf]

    def watch(k, volume, stats):
        v = volume.detach().cpu().numpy().astype(np.float64)
        errors.append(float(np.linalg.norm(v - truth_np) / np.linalg.norm(truth_np)))
        if k + 1 == 40:
            kept["rl40"] = v
        if errors[-1] < best[0]:
            best[0], kept["best"] = errors[-1], v
        return False

    last = RichardsonLucy(projector, max_iter=max_iter)(image, callback=watch).detach().cpu().numpy()
    projector.set_background(None)
    return errors, kept.get("rl40", last.astype(np.float64)), kept["best"]


def timed(fn, repeats: int) -> float:
    """The median wall time of ``fn()`` over ``repeats`` calls."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def time_ratio(projector, image, background, net, repeats: int) -> float:
    """The network's reconstruction time over RL-40's on one image, timed interleaved (median of ``repeats``)."""
    ratios = []
    for _ in range(repeats):
        projector.set_background(float(background))
        rl = timed(lambda: RichardsonLucy(projector, max_iter=40)(image), 1)
        projector.set_background(None)
        net.clear_cache()  # as a run that loads the network: Aᵀ1 is computed once per reconstruction, as RL does
        with torch.no_grad():
            t = timed(lambda: net(image, background), 1)
        ratios.append(t / rl)
    return statistics.median(ratios)


def train_here(kind: str, projector, steps: int, size: int, seed: int, quick: bool):
    """A network trained in this process on the default scene mix (the settings of configs/train_demo.yaml)."""
    torch.manual_seed(seed)
    model = UnrolledRL(projector, steps=3, channels=8) if kind == "unrolled" else DirectUNet(projector, channels=8, levels=2)
    data = SceneDataset(projector, (size, size), seed=seed)
    train(model, data, {"lr": 3e-3, "batch_size": 2 if quick else 4, "warmup_steps": min(20, steps // 4)}, steps)
    return model


def evaluate_scene(projector, net_models: dict[str, Any], image, truth, background, max_iter: int,
                   native: int, repeats: int) -> dict[str, dict[str, float]]:
    """Every method's figures on one scene: RL-40, RL at its best count (oracle) and each network."""
    errors, rl40, best = rl_curve(projector, image, truth, background, max_iter)
    truth_np = truth.numpy().astype(np.float64)
    volumes = {"RL 40": rl40, "RL best (oracle)": best}
    with torch.no_grad():
        for name, net in net_models.items():
            volumes[name] = net(image, background).numpy().astype(np.float64)
    rows = {}
    for name, v in volumes.items():
        rows[name] = {**volume_metrics(truth_np, v), **artifact_figures(v, native, projector.period)}
    rows["RL best (oracle)"]["iterations"] = int(np.argmin(errors)) + 1
    rows["RL 40"]["time_ratio"] = 1.0
    for name, net in net_models.items():
        rows[name]["time_ratio"] = time_ratio(projector, image, background, net, repeats)
    rows["truth"] = {**artifact_figures(truth_np, native, projector.period)}
    return rows


def mean_rows(per_scene: list[dict[str, dict[str, float]]]) -> dict[str, dict[str, float]]:
    """The mean of every figure over the scenes (NaN-free figures only)."""
    out: dict[str, dict[str, float]] = {}
    for name in per_scene[0]:
        keys = per_scene[0][name].keys()
        out[name] = {k: float(np.mean([s[name][k] for s in per_scene])) for k in keys}
    return out


def table(rows: dict[str, dict[str, float]], title: str) -> str:
    """A Markdown table of the methods' mean figures."""
    lines = [f"**{title}**", "",
             "| method | NRMSE | PSNR (dB) | SSIM | native plane: periodic share | native plane: share of light | time / RL-40 |",
             "|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        cells = [f"{r[k]:.3f}" if k in r else "" for k in ("nrmse",)] + \
                [f"{r['psnr_db']:.2f}" if "psnr_db" in r else "", f"{r['ssim']:.3f}" if "ssim" in r else "",
                 f"{r['native_periodic']:.3f}", f"{r['native_light']:.3f}",
                 f"{r['time_ratio']:.3f}" if "time_ratio" in r else ""]
        label = name + (f" ({r['iterations']:.1f} it. on average)" if "iterations" in r else "")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def vesicle(steps: int, k: int, tv: float) -> dict[str, dict[str, float]]:
    """The vesicle: RL (the config's 15 iterations) against an UnrolledRL fine-tuned on the frame itself."""
    from lfdeconv.pipeline.inputs import background_path
    from lfdeconv.pipeline.model import build_model, set_background
    from lfdeconv.pipeline.run import measured_images

    ctx = run_context(REPO / "configs" / "guv_experimental.yaml")
    model = build_model(ctx)
    image_np = measured_images(ctx, model)[0]
    set_background(model, image_np.shape, background_path(ctx.cfg))
    P = model.projector
    image = torch.from_numpy(np.ascontiguousarray(image_np)).to(P.dtype)
    native = int(np.argmin(np.abs(np.asarray(model.psf.depths))))
    t0 = time.perf_counter()
    rl = RichardsonLucy(P, max_iter=ctx.cfg.reconstruction.iterations)(image)
    t_rl = time.perf_counter() - t0
    torch.manual_seed(0)
    net = UnrolledRL(P, steps=k, channels=4, layers=1)
    with torch.no_grad():
        untrained = net(image)
    t0 = time.perf_counter()
    history = finetune(net, image, steps=steps, lr=2e-3, tv=tv).history
    t_ft = time.perf_counter() - t0
    with torch.no_grad():
        t0 = time.perf_counter()
        tuned = net(image)
        t_net = time.perf_counter() - t0
    rows = {}
    for name, v, t in ((f"RL {ctx.cfg.reconstruction.iterations}", rl, t_rl), (f"RL {k} (the untrained network)", untrained, None),
                       (f"UnrolledRL K={k}, fine-tuned {steps} steps", tuned, t_net)):
        v_np = v.numpy().astype(np.float64)
        rows[name] = {"deviance": poisson_deviance(P, v, image), **artifact_figures(v_np, native, P.period)}
        if t is not None:
            rows[name]["time_ratio"] = t / t_rl
    rows[f"UnrolledRL K={k}, fine-tuned {steps} steps"]["finetune_ratio"] = t_ft / t_rl
    rows["_history"] = {"nll_first": history[0]["nll"], "nll_last": history[-1]["nll"]} if history else {}
    return rows


def vesicle_table(rows: dict[str, dict[str, float]]) -> str:
    lines = ["**The vesicle (examples/guv, no truth)**", "",
             "| method | Poisson deviance per pixel | native plane: periodic share | native plane: share of light | time / RL |",
             "|---|---|---|---|---|"]
    for name, r in rows.items():
        if name.startswith("_"):
            continue
        lines.append(f"| {name} | {r['deviance']:.4f} | {r['native_periodic']:.3f} | {r['native_light']:.3f} | "
                     + (f"{r['time_ratio']:.3f}" if "time_ratio" in r else "") + " |")
    return "\n".join(lines)


def figure(path: Path, truth: np.ndarray, volumes: dict[str, np.ndarray], errors: list[float],
           nets: dict[str, float], native: int) -> None:
    """Native plane and lateral MIP of one scene per method, and RL's NRMSE against its iterations."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = {"truth": truth, **volumes}
    fig, axes = plt.subplots(2, len(panels) + 1, figsize=(2.3 * (len(panels) + 1), 4.8))
    top_native, top_mip = float(truth[native].max()), float(truth.max(axis=0).max())
    for col, (name, v) in enumerate(panels.items()):
        axes[0, col].imshow(v[native], cmap="magma", vmin=0, vmax=top_native)
        axes[1, col].imshow(v.max(axis=0), cmap="magma", vmin=0, vmax=top_mip)
        axes[0, col].set_title(name, fontsize=8)
        for row in (0, 1):
            axes[row, col].set_xticks([])
            axes[row, col].set_yticks([])
    axes[0, 0].set_ylabel("native plane (z = 0)", fontsize=8)
    axes[1, 0].set_ylabel("max over depth", fontsize=8)
    ax = axes[0, -1]
    ax.plot(np.arange(1, len(errors) + 1), errors, color="k", label="RL")
    for (name, e), color in zip(nets.items(), ("tab:red", "tab:blue")):
        ax.axhline(e, color=color, ls="--", label=name)
    ax.set_xlabel("RL iterations", fontsize=8)
    ax.set_ylabel("NRMSE", fontsize=8)
    ax.legend(fontsize=6)
    ax.tick_params(labelsize=7)
    axes[1, -1].axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def networks(args, projector) -> dict[str, Any]:
    """The unrolled network and the direct baseline: loaded (``--model``, ``--direct-model``) or trained here."""
    size = 14 if args.quick else 63
    steps = 2 if args.quick else args.train_steps
    unrolled = load_model(args.model, projector) if args.model else train_here("unrolled", projector, steps, size, 0, args.quick)
    direct = load_model(args.direct_model, projector) if args.direct_model else \
        train_here("direct", projector, steps, size, 0, args.quick)
    return {"unrolled": unrolled, "direct": direct}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true",
                    help="seconds: 14 x 14 px scenes, 2 training steps, 1 scene of each set, 2 sub-depths, no vesicle")
    ap.add_argument("--model", type=Path, help="model.pt of the unrolled network (lfdeconv train configs/train_demo.yaml)")
    ap.add_argument("--direct-model", type=Path, help="model.pt of a DirectUNet (default: trained here)")
    ap.add_argument("--train-steps", type=int, default=300, help="training steps of the networks trained here")
    ap.add_argument("--scenes", type=int, default=4, help="held-out scenes per set")
    ap.add_argument("--max-iter", type=int, default=100, help="RL iterations searched for the best count")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved timing repeats per scene")
    ap.add_argument("--vesicle-steps", type=int, default=20, help="self-supervised fine-tuning steps on the vesicle")
    ap.add_argument("--no-vesicle", action="store_true")
    ap.add_argument("--threads", type=int, help="torch threads (default: torch's); 1 on a busy machine, where more "
                    "threads spin and slow every method")
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_learned"))
    ap.add_argument("--figure", type=Path, help="also write the figure here (e.g. docs/learned_bench.png)")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    projector, psf = demo_projector()
    native = int(np.argmin(np.abs(np.asarray(DEMO_DEPTHS))))
    nets = networks(args, projector)
    n = 1 if args.quick else args.scenes
    size = 14 if args.quick else 63
    max_iter = 40 if args.quick else args.max_iter
    fine = evaluation_dataset(projector, (size, size), optics="small", depths_um=DEMO_DEPTHS, seed=10_000, length=n,
                              scenes=SceneConfig(z_scale_px=psf.dz / psf.voxel[1]), depth_factor=2 if args.quick else 3)
    sets = {"fine": [tuple(s) for s in fine], "demo": [demo_scene(projector, 1000 + i, size) for i in range(n)]}
    report: dict[str, Any] = {"settings": vars(args) | {"out": str(args.out), "model": str(args.model),
                                                        "direct_model": str(args.direct_model), "figure": str(args.figure)}}
    for name, scenes in sets.items():
        per_scene = [evaluate_scene(projector, nets, *s, max_iter, native, 1 if args.quick else args.repeats) for s in scenes]
        report[name] = {"mean": mean_rows(per_scene), "scenes": per_scene}
        print(table(report[name]["mean"], f"{name} scenes ({n}), mean"), "\n", flush=True)
    image, truth, background = sets["demo"][0]
    errors, rl40, best = rl_curve(projector, image, truth, background, max_iter)
    with torch.no_grad():
        vols = {k: v(image, background).numpy() for k, v in nets.items()}
    for path in (args.out / "learned_bench.png", args.figure):
        if path is not None:
            figure(path, truth.numpy(), {"RL 40": rl40, "RL best": best, **vols}, errors,
                   {k: float(np.linalg.norm(v - truth.numpy()) / np.linalg.norm(truth.numpy())) for k, v in vols.items()},
                   native)
    if not (args.quick or args.no_vesicle):
        report["vesicle"] = vesicle(args.vesicle_steps, 3, 1e-3)
        print(vesicle_table(report["vesicle"]), flush=True)
    (args.out / "bench_learned.json").write_text(json.dumps(report, indent=1, default=str))
    return report


if __name__ == "__main__":
    main()
