"""Executing a run config: PSF, scene, data, reconstruction, outputs (what ``lfdeconv run`` and ``demo`` do).

:func:`execute` is the whole pipeline for one validated :class:`lfdeconv.config.RunConfig`; the
command line (:mod:`lfdeconv.cli`) only parses arguments and reports errors.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np


__all__ = ["execute", "Timer", "UserError"]


class UserError(Exception):
    """An error in what the user asked for; printed without a traceback."""


def _say(message: str, quiet: bool = False) -> None:
    if not quiet:
        print(message, flush=True)


def _format_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.2f} {unit}"
        n /= 1024
    return f"{n:.2f} TiB"


class Timer:
    """Wall-clock times of named steps, in order."""

    def __init__(self) -> None:
        self.steps: dict[str, float] = {}

    def __call__(self, name: str) -> "_Step":
        return _Step(self, name)

    def table(self) -> str:
        width = max((len(k) for k in self.steps), default=4)
        lines = [f"  {k:<{width}}  {v:8.3f} s" for k, v in self.steps.items()]
        lines.append(f"  {'total':<{width}}  {sum(self.steps.values()):8.3f} s")
        return "\n".join(lines)


class _Step:
    def __init__(self, timer: Timer, name: str) -> None:
        self.timer, self.name = timer, name

    def __enter__(self) -> "_Step":
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.timer.steps[self.name] = self.timer.steps.get(self.name, 0.0) + time.perf_counter() - self.t0


def _progress(iterable: Any, quiet: bool, desc: str, **kw: Any) -> Any:
    from tqdm import tqdm

    return tqdm(iterable, desc=desc, disable=quiet or not sys.stderr.isatty(), file=sys.stderr, leave=False, **kw)


def _torch_device(name: str) -> Any:
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"device: {name!r} is not available on this machine; use device: cpu (or auto)")
    if name == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        raise UserError("device: 'mps' is not available on this machine; use device: cpu (or auto)")
    return torch.device(name)


def _select_depths(file_depths: tuple[float, ...] | None, wanted: list[float] | None, n_z: int,
                   path: str) -> tuple[list[int], list[float]]:
    from .schema import ConfigError

    if wanted is None:
        return list(range(n_z)), list(file_depths) if file_depths else [float(i) for i in range(n_z)]
    if file_depths is None:
        if len(wanted) != n_z:
            raise ConfigError(f"scene.depths_um: {path} records no depths and holds {n_z}; give exactly {n_z} "
                              f"depths (got {len(wanted)}) or leave scene.depths_um out")
        return list(range(n_z)), list(wanted)
    index = []
    for d in wanted:
        hits = [i for i, f in enumerate(file_depths) if abs(f - d) <= 1e-6 * max(1.0, abs(d))]
        if not hits:
            raise ConfigError(f"scene.depths_um: {d:g} µm is not among the depths of {path}: "
                              f"{[round(f, 6) for f in file_depths]}")
        index.append(hits[0])
    return index, list(wanted)


def _frames(cfg: Any) -> list[tuple[str, str, int | None]]:
    """(label, file, frame or None) for every image to reconstruct, from the headers only."""
    from .io import image_frames
    from .schema import ConfigError

    out = []
    many_files = len(cfg.data.images) > 1
    for path in cfg.data.images:
        try:
            frames = image_frames(path, cfg.data.frames)
        except IndexError as exc:
            raise ConfigError(f"data.frames: {exc}") from exc
        for f in frames:
            parts = [Path(path).stem] if many_files else []
            if f is not None and len(frames) > 1 or (f is not None and cfg.data.frames is not None):
                parts.append(f"t{f:04d}")
            out.append(("_".join(parts), path, f))
    return out


def _run_rl(projector: Any, image: Any, rc: Any, clamp_negative: bool, progress: bool) -> tuple[Any, dict]:
    """Richardson–Lucy (plain or accelerated) on one image; returns (volume tensor, summary dict)."""
    from .reconstruct import RichardsonLucy
    from .schema import ConfigError

    try:
        rl = RichardsonLucy(projector, max_iter=rc.iterations, rel_tol=rc.stop.rel_change,
                            time_limit_s=rc.stop.time_limit_s, accelerate=rc.method == "rl_accelerated",
                            progress=progress, clamp_negative=clamp_negative, **rc.options)
    except TypeError as exc:
        raise ConfigError(f"reconstruction.options: {exc}") from exc
    volume, hist = rl.reconstruct(image)
    summary = {"iterations": hist.iterations, "stop_reason": hist.stop_reason,
               "final_nll": hist.final_nll,
               "last_rel_change": hist.rel_change[-1] if hist.rel_change else None,
               "zero_sensitivity_voxels": hist.zero_sensitivity_voxels, "clamped_pixels": hist.clamped_pixels,
               "nll": hist.nll, "rel_change": hist.rel_change}
    return volume, summary


def _gradient_stop(stop: Any, start: Any) -> tuple[Any, dict]:
    """A ``fit`` callback applying ``reconstruction.stop`` to the gradient method, and its state."""
    import torch

    state = {"prev": start.detach().clone(), "t0": time.perf_counter(), "rel": None, "why": "iterations"}

    def callback(step: int, loss: float, m: Any) -> bool:
        with torch.no_grad():
            v = m.volume().detach()
            rel = float(torch.linalg.vector_norm(v - state["prev"]) / torch.linalg.vector_norm(state["prev"]).clamp_min(1e-30))
            state["prev"] = v.clone()
        state["rel"] = rel
        if stop.rel_change is not None and rel < stop.rel_change:
            state["why"] = f"relative change {rel:.3g} < {stop.rel_change:g}"
            return True
        if stop.time_limit_s is not None and time.perf_counter() - state["t0"] > stop.time_limit_s:
            state["why"] = f"time limit {stop.time_limit_s:g} s"
            return True
        return False

    return callback, state


def _run_gradient(projector: Any, image: Any, rc: Any, clamp_negative: bool, progress: bool) -> tuple[Any, dict]:
    """The gradient method on one image; returns (volume tensor, summary dict)."""
    from .reconstruct.gradient import GradientReconstruction
    from .schema import ConfigError

    try:
        model = GradientReconstruction(projector, image, loss=rc.loss, regularizer=rc.regularizer,
                                       clamp_negative=clamp_negative, **rc.options)
    except TypeError as exc:
        raise ConfigError(f"reconstruction.options: {exc}") from exc
    callback, state = _gradient_stop(rc.stop, model.volume())
    hist = model.fit(rc.iterations, rc.optimizer, lr=rc.step_size, callback=callback, progress=progress)
    summary = {"iterations": hist.steps, "stop_reason": state["why"], "final_loss": hist.final_loss,
               "last_rel_change": state["rel"], "loss": hist.loss, "notes": hist.notes}
    return model.volume().detach(), summary


def _reconstruct(projector: Any, image: Any, rc: Any, clamp_negative: bool, progress: bool) -> tuple[Any, dict]:
    """Run the configured method on one image; returns (volume tensor, summary dict)."""
    run = _run_gradient if rc.method == "gradient" else _run_rl
    return run(projector, image, rc, clamp_negative, progress)


# ---------------------------------------------------------------------------------------------
# the steps of a run, in order


@dataclass
class _OutputPlan:
    """Every file a run writes, named before any work starts."""

    dir: Path
    volumes: list[Path]
    files: dict[str, Path]  # config, metrics and, when asked for, truth, image, psf, figure

    def paths(self) -> list[Path]:
        return [*self.volumes, *self.files.values()]


@dataclass
class _Psf:
    """The PSF of a run with its depths and calibration."""

    H: Any  # tensor (n_z, n_y, n_x, n_t, n_s) in the run's dtype, on the CPU
    depths: list[float]  # µm, one per plane
    voxel: tuple[float, float]  # lateral voxel size (dy, dx), µm
    meta: dict[str, Any]  # provenance stored with psf.save
    index: list[int] | None = None  # depths for the Scene (None: all of H)

    @property
    def dz(self) -> float:
        """The mean depth step (µm; 1 for one plane)."""
        return float(np.mean(np.abs(np.diff(self.depths)))) if len(self.depths) > 1 else 1.0

    @property
    def voxel_um(self) -> tuple[float, float, float]:
        """(dz, dy, dx) in µm, for the volume TIFFs."""
        return (self.dz or 1.0, self.voxel[0], self.voxel[1])


@dataclass
class _Results:
    """What a run produced, in memory, before it is written."""

    images: list[np.ndarray]  # the (Y, X) images reconstructed, after scene.roi
    truth: np.ndarray | None  # the synthetic ground truth (n_z, Y, X), else None
    volumes: list[np.ndarray] = field(default_factory=list)
    summaries: list[dict[str, Any]] = field(default_factory=list)


def _background_path(cfg: Any) -> str | None:
    return cfg.scene.background if isinstance(cfg.scene.background, str) else None


def _input_paths(cfg: Any) -> list[str]:
    return [p for p in [cfg.psf.file, *cfg.data.images, _background_path(cfg)] if p]


def _check_inputs(cfg: Any) -> None:
    """Refuse missing input files and inconsistent data settings before anything is read."""
    from .schema import ConfigError

    named = [("psf.file", cfg.psf.file), *(("data.images", p) for p in cfg.data.images),
             ("scene.background", _background_path(cfg))]
    for key, p in named:
        if p and not Path(p).is_file():
            raise FileNotFoundError(f"{key}: {p}: no such file (a relative path in a config file is relative to "
                                    "that file's folder)")
    if cfg.data.synthetic is not None and cfg.scene.roi is not None:
        raise ConfigError("scene.roi: a synthetic phantom is made at the region's size; set data.synthetic.size "
                          "instead of scene.roi")


def _plan_outputs(cfg: Any, frames: list[tuple[str, str, int | None]]) -> _OutputPlan:
    """The output files of a run: one volume per frame, the config and metrics, and the extras asked for."""
    from .schema import ConfigError

    out_dir = Path(cfg.output.dir)
    vol_name = Path(cfg.output.volume)
    volumes = [out_dir / (vol_name.name if not label else f"{vol_name.stem}_{label}{vol_name.suffix}")
               for label, _, _ in frames]
    files = {"config": out_dir / cfg.output.config, "metrics": out_dir / cfg.output.metrics}
    if cfg.data.synthetic:
        files["truth"] = out_dir / "truth.tif"
        files["image"] = out_dir / "image.tif"
    if cfg.psf.save:
        files["psf"] = out_dir / cfg.psf.save
    if cfg.output.figure:
        files["figure"] = out_dir / cfg.output.figure
    plan = _OutputPlan(out_dir, volumes, files)
    paths = plan.paths()
    if len(set(paths)) != len(paths):
        raise ConfigError(f"output: two outputs share a name in {out_dir}: {sorted(str(p.name) for p in paths)}")
    return plan


def _check_outputs(plan: _OutputPlan, overwrite: bool, inputs: list[str]) -> None:
    """Refuse outputs that exist (without ``overwrite``), are inputs, or are folders."""
    from .io import check_output

    for p in plan.paths():
        check_output(p, overwrite, inputs)


def _simulated_psf(cfg: Any, dtype: Any, timer: Timer, quiet: bool) -> _Psf:
    from .schema import ConfigError, to_mapping
    from .simulate import load_optics, simulate_psf

    optics = load_optics(cfg.psf.simulate.optics)
    source = cfg.psf.simulate.optics if isinstance(cfg.psf.simulate.optics, str) else "inline optics"
    _say(f"simulating the PSF ({source}, {len(cfg.scene.depths_um)} depths)...", quiet)
    with timer("simulate PSF"):
        try:
            sim = simulate_psf(optics, cfg.scene.depths_um, dtype=dtype, **cfg.psf.simulate.options)
        except TypeError as exc:
            raise ConfigError(f"psf.simulate.options: {exc}") from exc
    voxel = tuple(float(v) for v in optics.voxel_pitch_um)
    return _Psf(sim.H.detach().to(dtype), [float(d) for d in sim.depths_um], voxel,
                {"voxel_um": list(voxel), "optics": to_mapping(optics)})


def _psf_from_file(cfg: Any, dtype: Any, timer: Timer) -> _Psf:
    import torch

    from .io import open_psf

    with timer("read PSF"):
        with open_psf(cfg.psf.file, mmap=False) as psf:
            if psf.kind != "H":
                raise UserError(f"psf.file: {cfg.psf.file} holds {psf.kind}; a run needs H "
                                f"(`lfdeconv transpose` turns Ht back into H)")
            index, depths = _select_depths(psf.depths_um, cfg.scene.depths_um, psf.n_z, cfg.psf.file)
            H = torch.from_numpy(np.stack([psf.depth(i) for i in index])).to(dtype)  # only the wanted depths
            voxel_meta = psf.metadata.get("extra", {}).get("voxel_um")
    return _Psf(H, depths, tuple(cfg.scene.voxel_um or voxel_meta or (1.0, 1.0)), {})


def _load_psf(cfg: Any, dtype: Any, timer: Timer, quiet: bool) -> _Psf:
    """Simulate or read the PSF (only the depths the scene models); checked with ``validate_psf``."""
    import lfdeconv

    psf = _simulated_psf(cfg, dtype, timer, quiet) if cfg.psf.simulate is not None else _psf_from_file(cfg, dtype, timer)
    if cfg.scene.voxel_um:
        psf.voxel = tuple(cfg.scene.voxel_um)
    psf.meta["voxel_um"] = list(psf.voxel)
    lfdeconv.validate_psf(psf.H)
    return psf


def _read_background(cfg: Any, dtype: Any) -> Any:
    """``scene.background``: None, a number, or an image tensor (Y, X) on the CPU (not yet cropped)."""
    import torch

    from .io import read_image
    from .schema import ConfigError

    path = _background_path(cfg)
    if path is not None:
        bg, _ = read_image(path)
        if bg.ndim != 2:
            raise ConfigError(f"scene.background: {path} must be one image (y, x), got {bg.shape}")
        return torch.from_numpy(np.ascontiguousarray(bg, dtype=np.float64)).to(dtype)
    return float(cfg.scene.background) if cfg.scene.background else None


def _build_projector(cfg: Any, psf: _Psf, dtype: Any, device: Any, timer: Timer, quiet: bool) -> tuple[Any, Any]:
    """The :class:`~lfdeconv.scene.Scene` and its projector on ``device``; reports the PSF used."""
    from .scene import Scene

    roi = tuple(cfg.scene.roi) if cfg.scene.roi is not None else None
    scene = Scene(depths=psf.index, roi=roi, background=None, kernel_threshold=cfg.scene.kernel_threshold)
    with timer("build projector"):
        projector, crop_report = scene.projector(psf.H, dtype=dtype, transpose_mode=cfg.psf.transpose)
        projector = projector.to(device)
    n_z, n_y, n_x, n_t, n_s = projector.H.shape
    _say(f"PSF H {tuple(projector.H.shape)} ({cfg.dtype}), period {n_y} x {n_x} px, kernel {n_t} x {n_s} px"
         + (f"; kernels cropped at {cfg.scene.kernel_threshold:g} of the peak, dropping at most "
            f"{100 * crop_report.max_dropped_energy:.3g}% of a depth's energy" if crop_report else ""), quiet)
    return scene, projector


def _synthetic_data(cfg: Any, psf: _Psf, projector: Any, background: Any, timer: Timer) -> _Results:
    """Image a phantom through the projector with Poisson noise: the image and the ground truth."""
    import torch

    from .phantom import make_phantom
    from .schema import ConfigError

    synthetic, dtype, device = cfg.data.synthetic, projector.dtype, projector.device
    Y, X = synthetic.size
    rng = np.random.default_rng(cfg.seed)
    with timer("phantom"):
        g = make_phantom(synthetic.phantom, (projector.n_z, Y, X), synthetic.count, rng,
                         z_scale_px=psf.dz / max(psf.voxel[1], 1e-12) if psf.voxel != (1.0, 1.0) else 4.0)
    with timer("project + Poisson noise"):
        with torch.no_grad():
            clean = projector.project(torch.from_numpy(g).to(dtype=dtype, device=device))
        scale = synthetic.photons / float(clean.max())
        truth = g * scale
        bg_t = background if background is not None else 0.0
        if isinstance(bg_t, torch.Tensor) and tuple(bg_t.shape) != (Y, X):
            raise ConfigError(f"scene.background: the background image is {tuple(bg_t.shape)}, the synthetic "
                              f"images are {(Y, X)}")
        mu = (clean * scale + (bg_t.to(device) if isinstance(bg_t, torch.Tensor) else bg_t)).double().clamp_min(0)
        if synthetic.noise == "poisson":
            gen = torch.Generator(device="cpu").manual_seed(cfg.seed)
            image = torch.poisson(mu.cpu(), generator=gen)
        else:
            image = mu.cpu()
    return _Results([image.numpy().astype(np.float32)], truth)


def _read_data(cfg: Any, frames: list[tuple[str, str, int | None]], scene: Any) -> _Results:
    """Read every frame to reconstruct, cropped to ``scene.roi``."""
    from .io import read_frame
    from .schema import ConfigError

    images = []
    for label, path, frame in frames:
        img = read_frame(path, frame)
        try:
            images.append(np.asarray(scene.crop_image(img)))
        except ValueError as exc:
            raise ConfigError(f"scene.roi: {exc}") from exc
    return _Results(images, None)


def _set_background(projector: Any, scene: Any, background: Any, image_shape: tuple[int, ...]) -> None:
    """Put ``scene.background`` into the model, cropped to ``scene.roi`` and checked against the images."""
    import torch

    from .schema import ConfigError

    if isinstance(background, torch.Tensor):
        Y, X = image_shape
        if scene.roi is not None and tuple(background.shape) != (Y, X):
            background = scene.crop_image(background)
        if tuple(background.shape) != (Y, X):
            raise ConfigError(f"scene.background: the background image is {tuple(background.shape)} but the images "
                              f"are {(Y, X)} (after scene.roi)")
        background = background.to(projector.device)
    projector.set_background(background)


def _reconstruct_frames(cfg: Any, frames: list[tuple[str, str, int | None]], projector: Any, results: _Results,
                        timer: Timer, quiet: bool) -> None:
    """Reconstruct every image on its own; fills ``results.volumes`` and ``results.summaries``."""
    import torch

    method = {"rl": "Richardson-Lucy", "rl_accelerated": "accelerated Richardson-Lucy",
              "gradient": "gradient"}[cfg.reconstruction.method]
    progress = not quiet and sys.stderr.isatty()
    for (label, path, frame), image in zip(frames, results.images):
        t0 = time.perf_counter()
        with timer(f"reconstruct ({method})"):
            vol, summary = _reconstruct(projector, torch.from_numpy(np.ascontiguousarray(image)).to(projector.device),
                                        cfg.reconstruction, cfg.data.clamp_negative, progress)
        summary = {"image": path, "frame": frame, "seconds": time.perf_counter() - t0, **summary}
        vol_np = vol.detach().cpu().numpy()
        results.volumes.append(vol_np)
        results.summaries.append(summary)
        _say(f"reconstructed {label or 'image'} {tuple(results.images[0].shape)} -> volume {vol_np.shape}: "
             f"{summary['iterations']} iterations ({summary['stop_reason']}) in {summary['seconds']:.2f} s", quiet)


def _metrics(cfg: Any, psf: _Psf, projector: Any, results: _Results, timer: Timer, quiet: bool) -> dict[str, Any]:
    """The metrics record: versions, shapes, per-frame summaries and, with a ground truth, PSNR/SSIM/NRMSE."""
    import lfdeconv
    from .metrics import volume_metrics

    metrics: dict[str, Any] = {"lfdeconv_version": lfdeconv.__version__, "method": cfg.reconstruction.method,
                               "psf_shape": list(projector.H.shape), "depths_um": psf.depths,
                               "voxel_um": list(psf.voxel_um), "frames": results.summaries}
    if results.truth is not None:
        with timer("metrics"):
            metrics.update(volume_metrics(results.truth, results.volumes[0]))
        _say(f"PSNR {metrics['psnr_db']:.2f} dB, SSIM {metrics['ssim']:.3f}, NRMSE {metrics['nrmse']:.3f} "
             "(reconstruction vs ground truth)", quiet)
    return metrics


def _draw_figure(cfg: Any, path: Path, psf: _Psf, projector: Any, results: _Results, metrics: dict[str, Any],
                 overwrite: bool, timer: Timer) -> None:
    """The summary picture; Hᵀ comes from the projector, so it is the one the reconstruction used."""
    from . import figures

    H = projector.H.detach()
    with timer("compute Ht"):
        Ht = projector.transposed_psf()
    first = results.summaries[0]
    with timer("figure"):
        figures.demo_figure(path, results.truth, results.volumes[0], H.cpu().numpy(), Ht.cpu().numpy(),
                            depths_um=psf.depths, voxel_um=psf.voxel, image=results.images[0], overwrite=overwrite,
                            metrics={"PSNR (dB)": metrics["psnr_db"], "SSIM": metrics["ssim"]}
                            if results.truth is not None else None,
                            convergence=first.get("rel_change") or first.get("loss"),
                            convergence_label="relative change of the volume" if "rel_change" in first
                            else "objective",
                            title=f"lfdeconv {cfg.reconstruction.method}")


def _write_outputs(cfg: Any, plan: _OutputPlan, psf: _Psf, projector: Any, results: _Results,
                   metrics: dict[str, Any], overwrite: bool, timer: Timer) -> None:
    """Write the volumes, the extras, the metrics (with the timings) and the resolved config."""
    import json

    from .config import command_line, dump_yaml, provenance
    from .io import write_image, write_psf, write_text, write_volume

    files = plan.files
    with timer("write outputs"):
        plan.dir.mkdir(parents=True, exist_ok=True)
        for p, vol_np, res in zip(plan.volumes, results.volumes, results.summaries):
            write_volume(p, vol_np, voxel_um=psf.voxel_um, depths_um=psf.depths, overwrite=overwrite,
                         metadata={"method": cfg.reconstruction.method, "image": res["image"], "frame": res["frame"]})
        if results.truth is not None:
            write_volume(files["truth"], results.truth.astype(np.float32), voxel_um=psf.voxel_um,
                         depths_um=psf.depths, overwrite=overwrite, metadata={"what": "ground truth (photons per voxel)"})
            write_image(files["image"], results.images[0], pixel_um=psf.voxel, overwrite=overwrite,
                        metadata={"what": "simulated light-field image with Poisson noise (photons)"})
        if "psf" in files:
            write_psf(files["psf"], projector.H.detach().cpu().numpy(), "H", depths_um=psf.depths, metadata=psf.meta,
                      overwrite=overwrite)
    if "figure" in files:
        _draw_figure(cfg, files["figure"], psf, projector, results, metrics, overwrite, timer)
    metrics["timings_s"] = dict(timer.steps)
    write_text(files["metrics"], json.dumps(metrics, indent=2, default=float) + "\n", overwrite=overwrite)
    prov = provenance(cfg, command=command_line(), outputs=[str(p) for p in plan.paths()])
    write_text(files["config"], dump_yaml(prov), overwrite=overwrite)


def execute(cfg: Any, *, overwrite: bool = False, quiet: bool = False) -> dict[str, Any]:
    """Run a validated :class:`~lfdeconv.config.RunConfig`; returns the metrics written.

    Every input and output is checked before any work starts, so a missing input or an existing
    output (without ``overwrite``) stops the run at once.
    """
    import torch

    timer = Timer()
    overwrite = overwrite or cfg.output.overwrite
    dtype = {"float32": torch.float32, "float64": torch.float64}[cfg.dtype]
    device = _torch_device(cfg.device)
    _check_inputs(cfg)
    frames = [("", None, None)] if cfg.data.synthetic else _frames(cfg)
    plan = _plan_outputs(cfg, frames)
    _check_outputs(plan, overwrite, _input_paths(cfg))
    torch.manual_seed(cfg.seed)

    psf = _load_psf(cfg, dtype, timer, quiet)
    background = _read_background(cfg, dtype)
    scene, projector = _build_projector(cfg, psf, dtype, device, timer, quiet)
    if cfg.data.synthetic:
        results = _synthetic_data(cfg, psf, projector, background, timer)
    else:
        results = _read_data(cfg, frames, scene)
    _set_background(projector, scene, background, results.images[0].shape)
    _reconstruct_frames(cfg, frames, projector, results, timer, quiet)
    metrics = _metrics(cfg, psf, projector, results, timer, quiet)
    _write_outputs(cfg, plan, psf, projector, results, metrics, overwrite, timer)
    _say("times:\n" + timer.table(), quiet)
    _say(f"wrote {len(plan.paths())} files to {plan.dir}", quiet)
    return metrics
