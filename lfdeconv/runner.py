"""Executing a run config: PSF, scene, data, reconstruction, outputs (what ``lfdeconv run`` and ``demo`` do).

:func:`execute` is the whole pipeline for one validated :class:`lfdeconv.config.RunConfig`; the
command line (:mod:`lfdeconv.cli`) only parses arguments and reports errors.
"""
from __future__ import annotations

import sys
import time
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


def _reconstruct(projector: Any, image: Any, rc: Any, clamp_negative: bool, progress: bool) -> tuple[Any, dict]:
    """Run the configured method on one image; returns (volume tensor, summary dict)."""
    from .schema import ConfigError

    if rc.method in ("rl", "rl_accelerated"):
        from .reconstruct import RichardsonLucy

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
    import torch

    from .reconstruct.gradient import GradientReconstruction

    try:
        model = GradientReconstruction(projector, image, loss=rc.loss, regularizer=rc.regularizer,
                                       clamp_negative=clamp_negative, **rc.options)
    except TypeError as exc:
        raise ConfigError(f"reconstruction.options: {exc}") from exc
    state = {"prev": model.volume().detach().clone(), "t0": time.perf_counter(), "rel": None, "why": "iterations"}

    def callback(step: int, loss: float, m: Any) -> bool:
        with torch.no_grad():
            v = m.volume().detach()
            rel = float(torch.linalg.vector_norm(v - state["prev"]) / torch.linalg.vector_norm(state["prev"]).clamp_min(1e-30))
            state["prev"] = v.clone()
        state["rel"] = rel
        if rc.stop.rel_change is not None and rel < rc.stop.rel_change:
            state["why"] = f"relative change {rel:.3g} < {rc.stop.rel_change:g}"
            return True
        if rc.stop.time_limit_s is not None and time.perf_counter() - state["t0"] > rc.stop.time_limit_s:
            state["why"] = f"time limit {rc.stop.time_limit_s:g} s"
            return True
        return False

    hist = model.fit(rc.iterations, rc.optimizer, lr=rc.step_size, callback=callback, progress=progress)
    summary = {"iterations": hist.steps, "stop_reason": state["why"], "final_loss": hist.final_loss,
               "last_rel_change": state["rel"], "loss": hist.loss, "notes": hist.notes}
    return model.volume().detach(), summary


def execute(cfg: Any, *, overwrite: bool = False, quiet: bool = False) -> dict[str, Any]:
    """Run a validated :class:`~lfdeconv.config.RunConfig`; returns the metrics written.

    Every output is checked before any work starts, so an existing output (without ``overwrite``)
    stops the run at once.
    """
    import json

    import torch

    import lfdeconv
    from .config import command_line, dump_yaml, provenance
    from .metrics import volume_metrics
    from .phantom import make_phantom
    from .io import (check_output, open_psf, read_frame, read_image, write_image, write_psf, write_text,
                     write_volume)
    from .schema import ConfigError, to_mapping

    timer = Timer()
    overwrite = overwrite or cfg.output.overwrite
    out_dir = Path(cfg.output.dir)
    dtype = {"float32": torch.float32, "float64": torch.float64}[cfg.dtype]
    device = _torch_device(cfg.device)
    progress = not quiet and sys.stderr.isatty()
    synthetic = cfg.data.synthetic
    inputs = [p for p in [cfg.psf.file, *cfg.data.images,
                          cfg.scene.background if isinstance(cfg.scene.background, str) else None] if p]

    # --- inputs and outputs first: never start work that cannot finish ---------------------------
    named = [("psf.file", cfg.psf.file), *(("data.images", p) for p in cfg.data.images),
             ("scene.background", cfg.scene.background if isinstance(cfg.scene.background, str) else None)]
    for key, p in named:
        if p and not Path(p).is_file():
            raise FileNotFoundError(f"{key}: {p}: no such file (a relative path in a config file is relative to "
                                    "that file's folder)")
    frames = [("", None, None)] if synthetic else _frames(cfg)
    vol_name = Path(cfg.output.volume)
    outputs = {"config": out_dir / cfg.output.config, "metrics": out_dir / cfg.output.metrics}
    volume_paths = [out_dir / (vol_name.name if not label else f"{vol_name.stem}_{label}{vol_name.suffix}")
                    for label, _, _ in frames]
    if synthetic:
        outputs["truth"] = out_dir / "truth.tif"
        outputs["image"] = out_dir / "image.tif"
    if cfg.psf.save:
        outputs["psf"] = out_dir / cfg.psf.save
    if cfg.output.figure:
        outputs["figure"] = out_dir / cfg.output.figure
    all_out = [*volume_paths, *outputs.values()]
    if len(set(all_out)) != len(all_out):
        raise ConfigError(f"output: two outputs share a name in {out_dir}: {sorted(str(p.name) for p in all_out)}")
    for p in all_out:
        check_output(p, overwrite, inputs)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)

    # --- PSF ----------------------------------------------------------------------------------
    meta: dict[str, Any] = {}
    if cfg.psf.simulate is not None:
        from .simulate import load_optics, simulate_psf

        optics = load_optics(cfg.psf.simulate.optics)
        _say(f"simulating the PSF ({cfg.psf.simulate.optics if isinstance(cfg.psf.simulate.optics, str) else 'inline optics'}, "
             f"{len(cfg.scene.depths_um)} depths)...", quiet)
        with timer("simulate PSF"):
            try:
                sim = simulate_psf(optics, cfg.scene.depths_um, dtype=dtype, **cfg.psf.simulate.options)
            except TypeError as exc:
                raise ConfigError(f"psf.simulate.options: {exc}") from exc
        H = sim.H.detach().to(dtype)
        depths = [float(d) for d in sim.depths_um]
        voxel = tuple(float(v) for v in optics.voxel_pitch_um)
        meta = {"voxel_um": list(voxel), "optics": to_mapping(optics)}
        index = None
    else:
        with timer("read PSF"):
            with open_psf(cfg.psf.file, mmap=False) as psf:
                if psf.kind != "H":
                    raise UserError(f"psf.file: {cfg.psf.file} holds {psf.kind}; a run needs H "
                                    f"(`lfdeconv transpose` turns Ht back into H)")
                index, depths = _select_depths(psf.depths_um, cfg.scene.depths_um, psf.n_z, cfg.psf.file)
                H = torch.from_numpy(np.stack([psf.depth(i) for i in index])).to(dtype)
                index = None  # only the wanted depths were read
                voxel_meta = psf.metadata.get("extra", {}).get("voxel_um")
        voxel = tuple(cfg.scene.voxel_um or voxel_meta or (1.0, 1.0))
    if cfg.scene.voxel_um:
        voxel = tuple(cfg.scene.voxel_um)
    meta["voxel_um"] = list(voxel)
    lfdeconv.validate_psf(H)
    n_y, n_x = int(H.shape[1]), int(H.shape[2])
    dz = float(np.mean(np.abs(np.diff(depths)))) if len(depths) > 1 else 1.0
    voxel_um = (dz or 1.0, voxel[0], voxel[1])

    # --- background and scene ---------------------------------------------------------------------
    from .scene import Scene

    background: Any = None
    if isinstance(cfg.scene.background, str):
        bg, _ = read_image(cfg.scene.background)
        if bg.ndim != 2:
            raise ConfigError(f"scene.background: {cfg.scene.background} must be one image (y, x), got {bg.shape}")
        background = torch.from_numpy(np.ascontiguousarray(bg, dtype=np.float64)).to(dtype)
    elif cfg.scene.background:
        background = float(cfg.scene.background)
    roi = tuple(cfg.scene.roi) if cfg.scene.roi is not None else None
    scene = Scene(depths=index, roi=roi, background=None, kernel_threshold=cfg.scene.kernel_threshold)
    with timer("build projector"):
        projector, crop_report = scene.projector(H, dtype=dtype)
        projector = projector.to(device)
    H = projector.H.detach()
    n_z, n_y, n_x, n_t, n_s = H.shape
    _say(f"PSF H {tuple(H.shape)} ({cfg.dtype}), period {n_y} x {n_x} px, kernel {n_t} x {n_s} px"
         + (f"; kernels cropped at {cfg.scene.kernel_threshold:g} of the peak, dropping at most "
            f"{100 * crop_report.max_dropped_energy:.3g}% of a depth's energy" if crop_report else ""), quiet)
    with timer("compute Ht"):
        Ht = lfdeconv.transpose_psf(H.cpu(), mode=cfg.psf.transpose)

    # --- data ---------------------------------------------------------------------------------
    truth = None
    images: list[Any] = []
    if synthetic:
        Y, X = synthetic.size
        if roi is not None:
            raise ConfigError("scene.roi: a synthetic phantom is made at the region's size; set data.synthetic.size "
                              "instead of scene.roi")
        with timer("phantom"):
            g = make_phantom(synthetic.phantom, (n_z, Y, X), synthetic.count, rng,
                             z_scale_px=dz / max(voxel[1], 1e-12) if voxel != (1.0, 1.0) else 4.0)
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
        images.append(image.numpy().astype(np.float32))
    else:
        for label, path, frame in frames:
            img = read_frame(path, frame)
            try:
                images.append(np.asarray(scene.crop_image(img)))
            except ValueError as exc:
                raise ConfigError(f"scene.roi: {exc}") from exc
    Y, X = images[0].shape
    if isinstance(background, torch.Tensor):
        if roi is not None and tuple(background.shape) != (Y, X):
            background = scene.crop_image(background)
        if tuple(background.shape) != (Y, X):
            raise ConfigError(f"scene.background: the background image is {tuple(background.shape)} but the images "
                              f"are {(Y, X)} (after scene.roi)")
        background = background.to(device)
    projector.set_background(background)

    # --- reconstruct --------------------------------------------------------------------------
    method = {"rl": "Richardson-Lucy", "rl_accelerated": "accelerated Richardson-Lucy",
              "gradient": "gradient"}[cfg.reconstruction.method]
    results = []
    volumes = []
    for (label, path, frame), image in zip(frames, images):
        t0 = time.perf_counter()
        with timer(f"reconstruct ({method})"):
            vol, summary = _reconstruct(projector, torch.from_numpy(np.ascontiguousarray(image)).to(device),
                                        cfg.reconstruction, cfg.data.clamp_negative, progress)
        summary = {"image": path, "frame": frame, "seconds": time.perf_counter() - t0, **summary}
        vol_np = vol.detach().cpu().numpy()
        volumes.append(vol_np)
        _say(f"reconstructed {label or 'image'} {tuple(images[0].shape)} -> volume {vol_np.shape}: "
             f"{summary['iterations']} iterations ({summary['stop_reason']}) in {summary['seconds']:.2f} s", quiet)
        results.append(summary)

    metrics: dict[str, Any] = {"lfdeconv_version": lfdeconv.__version__, "method": cfg.reconstruction.method,
                               "psf_shape": list(H.shape), "depths_um": depths, "voxel_um": list(voxel_um),
                               "frames": results}
    if truth is not None:
        with timer("metrics"):
            metrics.update(volume_metrics(truth, volumes[0]))
        _say(f"PSNR {metrics['psnr_db']:.2f} dB, SSIM {metrics['ssim']:.3f}, NRMSE {metrics['nrmse']:.3f} "
             "(reconstruction vs ground truth)", quiet)

    # --- write ------------------------------------------------------------------------------------
    with timer("write outputs"):
        out_dir.mkdir(parents=True, exist_ok=True)
        for p, vol_np, res in zip(volume_paths, volumes, results):
            write_volume(p, vol_np, voxel_um=voxel_um, depths_um=depths, overwrite=overwrite,
                         metadata={"method": cfg.reconstruction.method, "image": res["image"], "frame": res["frame"]})
        if truth is not None:
            write_volume(outputs["truth"], truth.astype(np.float32), voxel_um=voxel_um, depths_um=depths,
                         overwrite=overwrite, metadata={"what": "ground truth (photons per voxel)"})
            write_image(outputs["image"], images[0], pixel_um=voxel, overwrite=overwrite,
                        metadata={"what": "simulated light-field image with Poisson noise (photons)"})
        if "psf" in outputs:
            write_psf(outputs["psf"], H.cpu().numpy(), "H", depths_um=depths, metadata=meta, overwrite=overwrite)
    if "figure" in outputs:
        from . import figures

        with timer("figure"):
            figures.demo_figure(outputs["figure"], truth, volumes[0], H.cpu().numpy(), Ht.cpu().numpy(),
                                depths_um=depths, voxel_um=voxel, image=images[0], overwrite=overwrite,
                                metrics={"PSNR (dB)": metrics["psnr_db"], "SSIM": metrics["ssim"]}
                                if truth is not None else None,
                                convergence=results[0].get("rel_change") or results[0].get("loss"),
                                convergence_label="relative change of the volume" if "rel_change" in results[0]
                                else "objective",
                                title=f"lfdeconv {cfg.reconstruction.method}")
    metrics["timings_s"] = dict(timer.steps)
    write_text(outputs["metrics"], json.dumps(metrics, indent=2, default=float) + "\n", overwrite=overwrite)
    prov = provenance(cfg, command=command_line(), outputs=[str(p) for p in [*volume_paths, *outputs.values()]])
    write_text(outputs["config"], dump_yaml(prov), overwrite=overwrite)
    _say("times:\n" + timer.table(), quiet)
    _say(f"wrote {len(volume_paths) + len(outputs)} files to {out_dir}", quiet)
    return metrics
