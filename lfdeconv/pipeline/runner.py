"""Executing a run config: PSF, scene, data, reconstruction, outputs (what ``lfdeconv run`` and ``demo`` do).

:func:`execute` is the whole pipeline for one validated :class:`lfdeconv.config.RunConfig`; the
command line (:mod:`lfdeconv.cli`) only parses arguments and reports errors.
"""
from __future__ import annotations

import contextlib
import dataclasses
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from lfdeconv.core.errors import UserError
from lfdeconv.core.resources import check_memory, check_whole_read
from lfdeconv.io.atomic import format_bytes
from lfdeconv.pipeline.report import Timer, progress, say

__all__ = ["execute", "Timer", "UserError"]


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
    from lfdeconv.config.schema import ConfigError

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
    from lfdeconv.config.schema import ConfigError
    from lfdeconv.pipeline.series import series_frames

    out = []
    paths = [cfg.data.raw.image] if cfg.data.raw is not None else cfg.data.images
    many_files = len(paths) > 1
    for path in paths:
        try:
            frames = series_frames(path, cfg.data.frames)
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
    from lfdeconv.reconstruct import RichardsonLucy
    from lfdeconv.config.schema import ConfigError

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
    """A ``fit`` callback applying ``reconstruction.stop`` to the gradient method, and its state.

    The relative change is Richardson–Lucy's (:func:`~lfdeconv.reconstruct.richardson_lucy.relative_change`),
    so ``reconstruction.stop.rel_change`` means the same for every method.
    """
    import torch

    from lfdeconv.reconstruct.richardson_lucy import relative_change

    state = {"prev": start.detach().clone(), "t0": time.perf_counter(), "rel": None, "why": "iterations"}

    def callback(step: int, loss: float, m: Any) -> bool:
        with torch.no_grad():
            v = m.volume().detach()
            rel = float(relative_change(v[None], state["prev"][None])[0])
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
    from lfdeconv.reconstruct.gradient import GradientReconstruction
    from lfdeconv.config.schema import ConfigError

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
    store: Path | None = None  # output.format zarr: the OME-Zarr store (t, z, y, x), written frame by frame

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
    lenslet_period: tuple[int, int] | None = None  # pixels per lenslet on a coarser voxel grid (None: H's classes)

    @property
    def dz(self) -> float:
        """The mean depth step (µm; 1 for one plane)."""
        return float(np.mean(np.abs(np.diff(self.depths)))) if len(self.depths) > 1 else 1.0

    @property
    def pixel_um(self) -> tuple[float, float]:
        """The image pixel (dy, dx) in the sample, µm: the voxel on one grid, voxel · s / N on a coarser one."""
        if self.lenslet_period is None:
            return self.voxel
        s_y, s_x = (int(n) for n in self.H.shape[1:3])
        return (self.voxel[0] * s_y / self.lenslet_period[0], self.voxel[1] * s_x / self.lenslet_period[1])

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
    calibration: Any = None  # data.raw: the lattice and rectification (lfdeconv.raw.sensor.RawCalibration)
    raw_model: dict[str, Any] = field(default_factory=dict)  # data.raw: background and flat field decided
    flat_divide: "_FlatDivide | None" = None  # data.raw.flat: divide, applied to every rectified frame


@dataclass
class _FlatDivide:
    """``data.raw.flat: divide``: a rectified frame over the gain; pixels the model leaves dark keep the background."""

    gain: np.ndarray  # (Y, X)
    background: Any  # a number or an image (Y, X)

    def __call__(self, img: np.ndarray) -> np.ndarray:
        g, b = self.gain, self.background
        return np.where(g > 0, b + (img - b) / np.where(g > 0, g, 1.0), b).astype(img.dtype)


def _raw_paths(cfg: Any) -> list[tuple[str, str | None]]:
    """(config key, path) of every file ``data.raw`` names."""
    raw = cfg.data.raw
    if raw is None:
        return []
    return [("data.raw.image", raw.image), ("data.raw.white", raw.white), ("data.raw.lattice", raw.lattice),
            ("data.raw.dark", raw.dark if isinstance(raw.dark, str) else None)]


def _background_path(cfg: Any) -> str | None:
    from lfdeconv.config.run_config import BACKGROUND_AUTO

    bg = cfg.scene.background
    return bg if isinstance(bg, str) and bg != BACKGROUND_AUTO else None


def _input_paths(cfg: Any) -> list[str]:
    return [p for p in [cfg.psf.file, *cfg.data.images, _background_path(cfg), *(p for _, p in _raw_paths(cfg))] if p]


def _check_inputs(cfg: Any) -> None:
    """Refuse missing input files and inconsistent data settings before anything is read."""
    from lfdeconv.io.errors import require_file
    from lfdeconv.config.schema import ConfigError

    named = [("psf.file", cfg.psf.file), *(("data.images", p) for p in cfg.data.images),
             ("scene.background", _background_path(cfg)), *_raw_paths(cfg)]
    for key, p in named:
        if p and not (key in ("data.images", "data.raw.image") and Path(p).is_dir()):  # a folder of frames, Zarr
            require_file(p, f"{key}: ", "a relative path in a config file is relative to that file's folder")
    if cfg.data.synthetic is not None and cfg.scene.roi is not None:
        raise ConfigError("scene.roi: a synthetic phantom is made at the region's size; set data.synthetic.size "
                          "instead of scene.roi")
    _check_options(cfg.reconstruction)


#: What the runner sets itself from the config, by method class: the config key to use instead.
_SET_BY_THE_RUNNER = {"projector": "psf", "image": "data", "max_iter": "reconstruction.iterations",
                      "rel_tol": "reconstruction.stop.rel_change", "time_limit_s": "reconstruction.stop.time_limit_s",
                      "accelerate": "reconstruction.method: rl_accelerated", "progress": "--quiet",
                      "clamp_negative": "data.clamp_negative", "loss": "reconstruction.loss",
                      "regularizer": "reconstruction.regularizer"}


def _check_options(rc: Any) -> None:
    """Refuse unknown ``reconstruction.options`` keys before any work (the method's class is built late)."""
    import inspect

    from lfdeconv.reconstruct import GradientReconstruction, RichardsonLucy
    from lfdeconv.config.schema import ConfigError

    cls = GradientReconstruction if rc.method == "gradient" else RichardsonLucy
    params = inspect.signature(cls.__init__).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return
    allowed = sorted(k for k in params if k != "self" and k not in _SET_BY_THE_RUNNER)
    for key in rc.options:
        if key in _SET_BY_THE_RUNNER:
            raise ConfigError(f"reconstruction.options: {key!r} is set by {_SET_BY_THE_RUNNER[key]}, not here")
        if key not in params:
            raise ConfigError(f"reconstruction.options: {key!r} is not an option of {cls.__name__} (method "
                              f"{rc.method!r}); allowed: {allowed}")


def _plan_outputs(cfg: Any, frames: list[tuple[str, str, int | None]]) -> _OutputPlan:
    """The output files of a run: one volume per frame, the config and metrics, and the extras asked for."""
    from lfdeconv.config.schema import ConfigError

    out_dir = Path(cfg.output.dir)
    vol_name = Path(cfg.output.volume)
    store = out_dir / f"{vol_name.stem}.zarr" if cfg.output.format == "zarr" else None
    volumes = [] if store is not None else [
        out_dir / (vol_name.name if not label else f"{vol_name.stem}_{label}{vol_name.suffix}")
        for label, _, _ in frames]
    files = {"config": out_dir / cfg.output.config, "metrics": out_dir / cfg.output.metrics}
    if cfg.data.synthetic:
        files["truth"] = out_dir / "truth.tif"
        files["image"] = out_dir / "image.tif"
    if cfg.psf.save:
        files["psf"] = out_dir / cfg.psf.save
    if cfg.data.raw is not None:
        files["lattice"] = out_dir / "lattice.yaml"
        if store is None:  # a series in a store is rectified frame by frame, never held whole
            files["rectified"] = out_dir / "rectified.tif"
    if cfg.output.figure:
        files["figure"] = out_dir / cfg.output.figure
    if store is not None and (cfg.data.synthetic is not None or cfg.psf.save):
        raise ConfigError("output.format: zarr writes a series of measured frames; use output.format tiff for "
                          + ("data.synthetic" if cfg.data.synthetic is not None else "psf.save"))
    plan = _OutputPlan(out_dir, volumes, files, store)
    paths = plan.paths()
    if len(set(paths)) != len(paths):
        raise ConfigError(f"output: two outputs share a name in {out_dir}: {sorted(str(p.name) for p in paths)}")
    return plan


def _simulated_psf(cfg: Any, dtype: Any, timer: Timer, quiet: bool) -> _Psf:
    from lfdeconv.config.schema import ConfigError, to_mapping
    from lfdeconv.simulate import load_optics
    from lfdeconv.simulate.cache import cached_simulate_psf

    source = cfg.psf.simulate.optics if isinstance(cfg.psf.simulate.optics, str) else "inline optics"
    if cfg.data.raw is not None:  # the PSF follows the rectified pixel, pitch / N
        from lfdeconv.raw.sensor import rectified_optics

        optics = rectified_optics(cfg.psf.simulate.optics, cfg.data.raw.pixels_per_lenslet)
        if optics.grid != cfg.data.raw.grid:
            raise ConfigError(f"data.raw.grid: {cfg.data.raw.grid!r} but the optics ({source}) have a "
                              f"{optics.grid!r} lenslet grid; make them agree")
        source += f"; rectified pixel {optics.pixel_um:.4g} µm = pitch / {cfg.data.raw.pixels_per_lenslet}"
    else:
        optics = load_optics(cfg.psf.simulate.optics)
    say(f"PSF: simulation of {source}, {len(cfg.scene.depths_um)} depths...", quiet)
    with timer("simulate PSF"):
        try:  # in the simulation's own precision (options.dtype, float32 by default); H follows the run's
            result = cached_simulate_psf(optics, cfg.scene.depths_um, cache=cfg.psf.simulate.cache,
                                         voxels_per_lenslet=cfg.scene.voxels_per_lenslet, **cfg.psf.simulate.options)
        except TypeError as exc:
            raise ConfigError(f"psf.simulate.options: {exc}") from exc
        except ValueError as exc:
            if cfg.scene.voxels_per_lenslet is None:
                raise
            raise ConfigError(f"scene.voxels_per_lenslet: {exc}") from exc
    sim = result.psf
    say(result.describe(), quiet)
    voxel = tuple(float(v) for v in sim.voxel_um)
    meta = {"voxel_um": list(voxel), "optics": to_mapping(optics)}
    if not sim.voxel_grid.native:
        meta.update(voxels_per_lenslet=list(sim.voxels_per_lenslet), lenslet_period=list(sim.period))
    return _Psf(sim.H.detach().to(dtype), [float(d) for d in sim.depths_um], voxel, meta,
                lenslet_period=None if sim.voxel_grid.native else tuple(sim.period))


@contextlib.contextmanager
def _psf_source(cfg: Any) -> Iterator[Any]:
    """The open ``psf.file`` (its header read, its data not yet), or None for a simulated PSF."""
    from lfdeconv.io import open_psf

    path = cfg.psf.file
    if path is None:
        yield None
        return
    check_whole_read(path, "psf.file: ")
    with open_psf(path, mmap=True) as psf:
        if psf.kind != "H":
            raise UserError(f"psf.file: {path} holds {psf.kind}; a run needs H "
                            f"(`lfdeconv transpose` turns Ht back into H)")
        _check_raw_period(cfg, _file_lenslet_period(psf), path)
        yield psf


def _image_sizes(cfg: Any, frames: list[tuple[str, str, int | None]]) -> list[tuple[int, int]] | None:
    """(Y, X) of every image to reconstruct, after ``scene.roi``, from the headers; None if not known yet."""
    from lfdeconv.pipeline.series import frame_shape

    if cfg.data.synthetic is not None:
        return [tuple(cfg.data.synthetic.size)]
    if cfg.scene.roi is not None:
        y0, y1, x0, x1 = cfg.scene.roi
        return [(y1 - y0, x1 - x0)] * len(frames)
    if cfg.data.raw is not None:  # the rectified shape: exact from a lattice file, else bounded from the optics
        from lfdeconv.raw.sensor import rectified_shape

        optics = cfg.psf.simulate.optics if cfg.psf.simulate is not None else None
        shape = rectified_shape(cfg.data.raw, frame_shape(frames[0][1], frames[0][2]), optics)
        return None if shape is None else [shape] * len(frames)
    shapes = {path: frame_shape(path, None) for path in {p for _, p, _ in frames} if not Path(path).is_dir()}
    return [shapes[p] if p in shapes else frame_shape(p, f) for _, p, f in frames]


def run_memory(psf_shape: tuple[int, ...], image_shape: tuple[int, int], itemsize: int, *, batch: int = 1,
               workers: int = 1, processes: bool = False, shared_weights: bool = False) -> dict[str, int]:
    """The peak memory of a reconstruction, in bytes, estimated from the shapes alone (nothing is allocated).

    ``psf_shape`` is ``H``'s ``(n_z, n_y, n_x, n_t, n_s)`` as the scene models it; ``image_shape``
    the ``(Y, X)`` of a frame. Returns the parts and their ``total``:

    - ``psf``: ``H``; ``weights``: the forward and back polyphase weights,
      ``2 · T_y T_x · n_z (n_y n_x)²`` entries (SPEC §6 taps ``T``); ``build``: what building the
      projector adds for a moment (a copy of ``Hᵀ`` and of a zero-padded PSF, about 2 |H|);
    - ``frames``: about 10 volumes ``(n_z, Y, X)`` per frame in flight (the estimate, the ratio's
      back projection, the sensitivity, acceleration and convolution buffers), ``batch`` frames
      per task and one task per worker;
    - worker processes hold a projector each, beside the one of the ``lfdeconv run`` process;
    - ``shared_weights``: the projectors keep only the forward weight (``kept``) once built.
    """
    from lfdeconv.projector.functional import axis_taps

    n_z, n_y, n_x, n_t, n_s = psf_shape
    Y, X = image_shape
    psf = n_z * n_y * n_x * n_t * n_s * itemsize
    taps = axis_taps(n_y, n_t).n_taps * axis_taps(n_x, n_s).n_taps
    weights = 2 * taps * n_z * (n_y * n_x) ** 2 * itemsize
    frames = 10 * n_z * Y * X * itemsize * batch * max(workers, 1)
    copies = 1 + (max(workers, 1) if processes else 0)
    kept = weights // 2 if shared_weights else weights
    build = 2 * psf  # while building, the client also holds Ht and a zero-padded copy
    total = copies * (psf + kept) + max(build, frames)
    return {"psf": psf, "weights": weights, "kept": kept, "build": build, "frames": frames, "copies": copies,
            "total": total}


def _check_run_memory(cfg: Any, psf_shape: tuple[int, ...], image_shape: tuple[int, int], itemsize: int,
                      device: Any, engine: Any) -> None:
    """Refuse, in one line, a run whose estimated peak memory (:func:`run_memory`) exceeds what is available."""
    local = engine is None or engine.scheduler is None
    est = run_memory(psf_shape, image_shape, itemsize, batch=engine.batch if engine else 1,
                     workers=(engine.workers if engine and local else 1),
                     processes=bool(engine and local and engine.processes),
                     shared_weights=bool(engine and engine.weights == "shared"))
    parts = (f"PSF {format_bytes(est['psf'])} + polyphase weights {format_bytes(est['kept'])}"
             + (f", x {est['copies']} processes" if est["copies"] > 1 else "")
             + f", then the larger of the projector's build ({format_bytes(est['build'])}) and the frames in "
               f"flight ({format_bytes(est['frames'])})")
    advice = ("reduce it with fewer depths (scene.depths_um), a region (scene.roi), cropped kernels "
              "(scene.kernel_threshold)" + (", dtype float32" if itemsize > 4 else "")
              + (", --weights shared" if not (engine and engine.weights == "shared") else "")
              + (", a smaller --batch" if engine and engine.batch > 1 else "")
              + (", fewer --workers or threads instead of --processes" if est["copies"] > 1 else
                 ", fewer --workers" if engine and engine.workers > 1 else ""))
    check_memory(est["total"], f"this run ({parts})", device, advice)


def _check_resources(cfg: Any, plan: _OutputPlan, frames: list[tuple[str, str, int | None]], source: Any,
                     dtype: Any, device: Any, engine: Any = None) -> None:
    """Refuse a PSF that cannot fit in memory and outputs that cannot fit on disk, before reading the PSF.

    The PSF is counted in the run's dtype for the depths the scene models (a simulated PSF is
    counted once it is simulated); the outputs as the volumes, the ground truth and image of a
    synthetic run, the saved PSF and the figure, config and metrics.
    """
    import torch

    from lfdeconv.io.atomic import check_free_space

    itemsize = torch.empty((), dtype=dtype).element_size()
    psf_bytes = 0
    if source is not None:
        index, _ = _select_depths(source.depths_um, cfg.scene.depths_um, source.n_z, cfg.psf.file)
        n_z = len(index)
        psf_bytes = n_z * int(np.prod(source.shape[1:])) * itemsize
        advice = ("model fewer depths (scene.depths_um)" + (", use dtype float32" if itemsize > 4 else "")
                  + " or use a machine with more memory")
        check_memory(psf_bytes, f"psf.file: {cfg.psf.file}: the PSF ({n_z} of {source.n_z} depths of "
                      f"{tuple(source.shape[1:])} in {cfg.dtype})", device, advice)
    else:
        n_z = len(cfg.scene.depths_um)
    sizes = _image_sizes(cfg, frames)
    if sizes is None:
        return
    if source is not None:
        _check_run_memory(cfg, (n_z, *source.shape[1:]), max(sizes, key=lambda s: s[0] * s[1]), itemsize, device,
                          engine)
    need = sum(n_z * Y * X * itemsize for Y, X in sizes) + (psf_bytes if cfg.psf.save else 0)
    if cfg.data.synthetic is not None:
        Y, X = sizes[0]
        need += (n_z + 1) * Y * X * 4  # truth and image, float32
    need += (1 << 20 if cfg.output.figure else 0) + (16 << 10) + 64 * cfg.reconstruction.iterations * len(sizes)
    check_free_space(plan.dir, need, f"the {len(plan.paths())} outputs of this run")


def _psf_from_file(cfg: Any, psf: Any, dtype: Any, timer: Timer) -> _Psf:
    """Read the depths the scene models from the open PSF file ``psf``, one at a time, in the run's dtype."""
    import torch

    index, depths = _select_depths(psf.depths_um, cfg.scene.depths_um, psf.n_z, cfg.psf.file)
    with timer("read PSF"):
        H = torch.empty((len(index), *psf.shape[1:]), dtype=dtype)
        for j, i in enumerate(index):  # no second copy of the PSF in the file's dtype
            H[j] = torch.from_numpy(psf.depth(i))
    voxel_meta = psf.metadata.get("extra", {}).get("voxel_um")
    period = _file_lenslet_period(psf)
    return _Psf(H, depths, tuple(cfg.scene.voxel_um or voxel_meta or (1.0, 1.0)), {},
                lenslet_period=None if period == tuple(psf.shape[1:3]) else period)


def _file_lenslet_period(psf: Any) -> tuple[int, int]:
    """Pixels per lenslet of a PSF file: recorded for a coarser voxel grid (``lenslet_period``), else its classes."""
    period = psf.metadata.get("extra", {}).get("lenslet_period")
    return tuple(int(n) for n in period) if period is not None else tuple(int(n) for n in psf.shape[1:3])


def _check_raw_period(cfg: Any, period: tuple[int, int], path: str) -> None:
    """A PSF file for a raw frame must have the period that ``data.raw.pixels_per_lenslet`` rectifies to."""
    from lfdeconv.simulate.params import lattice_period
    from lfdeconv.config.schema import ConfigError

    raw = cfg.data.raw
    if raw is None:
        return
    want = lattice_period(raw.grid, raw.pixels_per_lenslet)
    if tuple(period) != want:
        raise ConfigError(f"psf.file: {path} has a lenslet period of {period[0]} x {period[1]} px, but data.raw "
                          f"rectifies to {want[0]} x {want[1]} px ({raw.grid} grid, pixels_per_lenslet "
                          f"{raw.pixels_per_lenslet}); set data.raw.pixels_per_lenslet to match the PSF, or use a PSF "
                          "simulated for the rectified pixel")


def _load_psf(cfg: Any, source: Any, dtype: Any, timer: Timer, quiet: bool) -> _Psf:
    """Simulate the PSF or read it from the open file ``source`` (only the depths the scene models).

    Checked with ``validate_psf``.
    """
    import lfdeconv

    if source is not None and cfg.scene.voxels_per_lenslet is not None:
        from lfdeconv.config.schema import ConfigError

        raise ConfigError("scene.voxels_per_lenslet: applies to a simulated PSF (psf.simulate); a PSF file has its "
                          "own voxel classes")
    psf = _simulated_psf(cfg, dtype, timer, quiet) if source is None else _psf_from_file(cfg, source, dtype, timer)
    if cfg.scene.voxel_um:
        psf.voxel = tuple(cfg.scene.voxel_um)
    psf.meta["voxel_um"] = list(psf.voxel)
    lfdeconv.validate_psf(psf.H)
    return psf


def _read_background(cfg: Any, dtype: Any) -> Any:
    """``scene.background``: None, a number, or an image tensor (Y, X) on the CPU (not yet cropped)."""
    import torch

    from lfdeconv.io import read_image
    from lfdeconv.config.schema import ConfigError

    from lfdeconv.config.run_config import BACKGROUND_AUTO

    path = _background_path(cfg)
    if path is not None:
        bg, _ = read_image(path)
        if bg.ndim != 2:
            raise ConfigError(f"scene.background: {path} must be one image (y, x), got {bg.shape}")
        return torch.from_numpy(np.ascontiguousarray(bg, dtype=np.float64)).to(dtype)
    if cfg.scene.background == BACKGROUND_AUTO:
        return None  # decided from the raw data (_raw_model)
    return float(cfg.scene.background) if cfg.scene.background else None


def _build_projector(cfg: Any, psf: _Psf, dtype: Any, device: Any, timer: Timer, quiet: bool,
                     weights: str = "both") -> tuple[Any, Any]:
    """The :class:`~lfdeconv.projector.scene.Scene` and its projector on ``device``; reports the PSF used."""
    from lfdeconv.projector.scene import Scene

    roi = tuple(cfg.scene.roi) if cfg.scene.roi is not None else None
    scene = Scene(depths=psf.index, roi=roi, background=None, kernel_threshold=cfg.scene.kernel_threshold,
                  lenslet_period=psf.lenslet_period)
    with timer("build projector"):
        projector, crop_report = scene.projector(psf.H, dtype=dtype, transpose_mode=cfg.psf.transpose, weights=weights)
        projector = projector.to(device)
    n_z, n_y, n_x, n_t, n_s = projector.H.shape
    grid = "" if projector.grid.native else f" ({n_y} x {n_x} voxels of {psf.voxel[0]:.4g} x {psf.voxel[1]:.4g} µm per lenslet)"
    say(f"PSF H {tuple(projector.H.shape)} ({cfg.dtype}), period {projector.period[0]} x {projector.period[1]} px{grid}, "
         f"kernel {n_t} x {n_s} px"
         + (f"; kernels cropped at {cfg.scene.kernel_threshold:g} of the peak, dropping at most "
            f"{100 * crop_report.max_dropped_energy:.3g}% of a depth's energy" if crop_report else ""), quiet)
    return scene, projector


def _synthetic_data(cfg: Any, psf: _Psf, projector: Any, background: Any, timer: Timer) -> _Results:
    """Image a phantom through the projector with Poisson noise: the image and the ground truth."""
    import torch

    from lfdeconv.simulate.phantom import make_phantom
    from lfdeconv.config.schema import ConfigError

    synthetic, dtype, device = cfg.data.synthetic, projector.dtype, projector.device
    Y, X = synthetic.size
    rng = np.random.default_rng(cfg.seed)
    with timer("phantom"):
        g = make_phantom(synthetic.phantom, projector.volume_shape((Y, X)), synthetic.count, rng,
                         z_scale_px=psf.dz / max(psf.voxel[1], 1e-12) if psf.voxel != (1.0, 1.0) else 4.0)
    with timer("project + Poisson noise"):
        with torch.no_grad():
            clean = projector.project(torch.from_numpy(g).to(dtype=dtype, device=device), image_shape=(Y, X))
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
    from lfdeconv.config.schema import ConfigError
    from lfdeconv.pipeline.series import read_series_frame as read_frame

    images = []
    for label, path, frame in frames:
        img = read_frame(path, frame)
        try:
            images.append(np.asarray(scene.crop_image(img)))
        except ValueError as exc:
            raise ConfigError(f"scene.roi: {exc}") from exc
        _check_image(images[-1], path, frame, cfg)
    return _Results(images, None)


def _check_image(image: np.ndarray, path: str, frame: int | None, cfg: Any) -> None:
    """Refuse an image the reconstruction would refuse, before any frame is reconstructed.

    The message names the file, the frame and the config key that changes the outcome.
    """
    import torch

    from lfdeconv.reconstruct.data import NegativeImageError, prepare_image

    key = "data.raw.image" if cfg.data.raw is not None else "data.images"
    where = f"{key}: {path}" + (f", frame {frame}" if frame is not None else "")
    dtype = {"float32": torch.float32, "float64": torch.float64}[cfg.dtype]
    try:
        prepare_image(image, dtype=dtype, clamp_negative=cfg.data.clamp_negative)
    except NegativeImageError as exc:
        raise UserError(f"{where} holds {exc.count} negative value(s) (minimum {exc.minimum:.3g}). Photon data are "
                        "nonnegative: model the background with scene.background instead of subtracting it, or "
                        "set data.clamp_negative: true to set negative pixels to 0") from None
    except (TypeError, ValueError) as exc:
        raise UserError(f"{where}: {exc}") from None


def _rectify(cfg: Any, calibration: Any, scene: Any, img: np.ndarray) -> np.ndarray:
    """A raw frame rectified with the run's one lattice and cropped to ``scene.roi``."""
    from lfdeconv.raw.sensor import rectify_frame
    from lfdeconv.config.schema import ConfigError

    img = rectify_frame(cfg.data.raw, calibration, img)
    try:
        return np.asarray(scene.crop_image(img))
    except ValueError as exc:
        raise ConfigError(f"scene.roi: {exc} (the region is in pixels of the rectified frame, "
                          f"{img.shape[0]} x {img.shape[1]})") from exc


def _raw_data(cfg: Any, frames: list[tuple[str, str, int | None]], scene: Any, timer: Timer,
              quiet: bool, n_frames: int | None = None) -> tuple[_Results, Any]:
    """Calibrate (or read) the lattice of ``data.raw`` and rectify the frames, cropped to ``scene.roi``.

    ``n_frames``: rectify only the first ones (a series rectifies the others frame by frame).
    """
    from lfdeconv.raw.sensor import calibrate_raw
    from lfdeconv.pipeline.series import read_series_frame as read_frame

    raw = cfg.data.raw
    first = read_frame(frames[0][1], frames[0][2])
    with timer("calibrate lattice"):
        calibration = calibrate_raw(raw, first.shape)
    lat = calibration.lattice
    from lfdeconv.viz.figures import pitch_text

    say(f"lenslet lattice {calibration.source}: {pitch_text(lat)}, angle "
         f"{lat.angle_deg:+.3f} deg, residual {lat.residual_px:.3f} px RMS over {lat.n_lenslets} lenslets; "
         f"rectified to {calibration.plan.output_shape[0]} x {calibration.plan.output_shape[1]} px "
         f"({raw.pixels_per_lenslet} px per lenslet)", quiet)
    images = []
    with timer("rectify"):
        for k, (label, path, frame) in enumerate(frames[:n_frames]):
            images.append(_rectify(cfg, calibration, scene, first if k == 0 else read_frame(path, frame)))
            _check_image(images[-1], path, frame, cfg)
    return _Results(images, None), calibration


def _raw_model(cfg: Any, projector: Any, scene: Any, calibration: Any, results: _Results, background: Any,
               quiet: bool) -> tuple[Any, dict[str, Any]]:
    """The background and gain of a raw recording; with ``flat: divide`` the frames are divided instead.

    Returns the background to model (a number, an image tensor or None) and what was decided.
    """
    import torch

    from lfdeconv.config.run_config import BACKGROUND_AUTO
    from lfdeconv.raw.sensor import estimate_background, sensor_gain

    raw = cfg.data.raw
    crop = lambda a: np.asarray(scene.crop_image(a))  # noqa: E731
    dark = calibration.dark
    if cfg.scene.background == BACKGROUND_AUTO or (dark is not None and not cfg.scene.background):
        if dark is not None:
            background = dark if np.isscalar(dark) else torch.from_numpy(crop(dark)).to(projector.dtype)
            how = f"the dark frame {raw.dark}"
        else:
            # from the first frame, as a series store decides it before the other frames are read
            background = estimate_background(results.images[0])
            how = f"{background:.4g} (0.5th percentile of the first rectified frame)"
    else:
        how = "scene.background"
    decided: dict[str, Any] = {"background": how if not np.isscalar(background) else float(background or 0.0),
                               "background_from": how, "flat": raw.flat}
    if raw.flat != "none":
        white_offset = dark if dark is not None else (background if np.isscalar(background) else 0.0)
        gain = sensor_gain(crop(calibration.white), projector.H, background=crop(white_offset)
                           if isinstance(white_offset, np.ndarray) else float(white_offset or 0.0),
                           lenslet_period=projector.period)
        decided["gain_range"] = [float(gain[gain > 0].min()), float(gain.max())]
        if raw.flat == "gain":
            projector.set_gain(torch.from_numpy(gain).to(dtype=projector.dtype, device=projector.device))
        else:  # divide: the frame over the gain; pixels the model leaves dark keep the background
            b = background if np.isscalar(background) or background is None else background.cpu().numpy()
            results.flat_divide = _FlatDivide(gain, 0.0 if b is None else b)
            results.images = [results.flat_divide(img) for img in results.images]
    say(f"background: {how}; flat field: {raw.flat}"
         + (f" (gain {decided['gain_range'][0]:.3g} to {decided['gain_range'][1]:.3g})" if "gain_range" in decided
            else ""), quiet)
    return background, decided


def _set_background(projector: Any, scene: Any, background: Any, image_shape: tuple[int, ...],
                    path: str | None = None) -> None:
    """Put ``scene.background`` into the model, cropped to ``scene.roi`` and checked against the images.

    ``path`` is the background's file, named in the errors.
    """
    import torch

    from lfdeconv.config.schema import ConfigError

    if isinstance(background, torch.Tensor):
        Y, X = image_shape
        if scene.roi is not None and tuple(background.shape) != (Y, X):
            background = scene.crop_image(background)
        if tuple(background.shape) != (Y, X):
            raise ConfigError(f"scene.background: the background image is {tuple(background.shape)} but the images "
                              f"are {(Y, X)} (after scene.roi)")
        background = background.to(projector.device)
    try:
        projector.set_background(background)
    except ValueError as exc:
        raise ConfigError(f"scene.background: {path + ': ' if path else ''}{exc}") from None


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
        say(f"reconstructed {label or 'image'} {tuple(image.shape)} -> volume {vol_np.shape}: "
             f"{summary['iterations']} iterations ({summary['stop_reason']}) in {summary['seconds']:.2f} s", quiet)


def _metrics(cfg: Any, psf: _Psf, projector: Any, results: _Results, timer: Timer, quiet: bool) -> dict[str, Any]:
    """The metrics record: versions, shapes, per-frame summaries and, with a ground truth, PSNR/SSIM/NRMSE."""
    import lfdeconv
    from lfdeconv.reconstruct.metrics import metrics_summary, volume_metrics

    metrics: dict[str, Any] = {"lfdeconv_version": lfdeconv.__version__, "method": cfg.reconstruction.method,
                               "psf_shape": list(projector.H.shape), "depths_um": psf.depths,
                               "voxel_um": list(psf.voxel_um), "frames": results.summaries}
    if results.calibration is not None:
        metrics["raw"] = {**results.calibration.provenance(), **results.raw_model}
    if results.truth is not None:
        with timer("metrics"):
            metrics.update(volume_metrics(results.truth, results.volumes[0]))
        say(f"reconstruction vs ground truth: {metrics_summary(metrics)}", quiet)
    return metrics


def _draw_figure(cfg: Any, path: Path, psf: _Psf, projector: Any, results: _Results, metrics: dict[str, Any],
                 overwrite: bool, timer: Timer) -> None:
    """The summary picture; Hᵀ comes from the projector, so it is the one the reconstruction used."""
    from lfdeconv.viz import figures

    H = projector.H.detach()
    with timer("compute Ht"):
        Ht = projector.transposed_psf()
    first = results.summaries[0]
    with timer("figure"):
        figures.demo_figure(path, results.truth, results.volumes[0], H.cpu().numpy(), Ht.cpu().numpy(),
                            depths_um=psf.depths, voxel_um=psf.voxel, image=results.images[0], overwrite=overwrite,
                            metrics={"PSNR (dB)": metrics["psnr_db"], "SSIM": metrics["ssim"],
                                     "NRMSE": metrics["nrmse"]}
                            if results.truth is not None else None,
                            convergence=first.get("rel_change") or first.get("loss"),
                            convergence_label="relative change of the volume" if "rel_change" in first
                            else "objective",
                            title=f"lfdeconv {cfg.reconstruction.method}",
                            **({} if results.truth is not None else {
                                "count_unit": "camera units",
                                "image_title": "rectified raw frame" if cfg.data.raw is not None
                                else "light-field image"}))


def _write_outputs(cfg: Any, plan: _OutputPlan, outputs: Any, psf: _Psf, projector: Any, results: _Results,
                   metrics: dict[str, Any], timer: Timer) -> None:
    """Write the volumes, the extras, the metrics (with the timings) and the resolved config.

    Everything goes to the staging folder of ``outputs`` (an :class:`~lfdeconv.io.atomic.OutputSet`);
    :func:`execute` publishes the set once every file is complete. An ``OSError`` (a full disk,
    a folder made read-only meanwhile) is reported as such: nothing was published.
    """
    try:
        _write_staged(cfg, plan, outputs, psf, projector, results, metrics, timer)
    except OSError as exc:
        from lfdeconv.io import OutputExistsError

        if isinstance(exc, OutputExistsError):
            raise
        import shutil

        try:  # a short write says only "N requested and M written": the free space tells why
            free = f"; {format_bytes(shutil.disk_usage(plan.dir).free)} free there"
        except OSError:
            free = ""
        raise OSError(f"writing the outputs to {plan.dir} failed ({exc.strerror or exc}{free}); none of them was "
                      "written (the outputs appear together, once all are complete)") from exc


def _write_staged(cfg: Any, plan: _OutputPlan, outputs: Any, psf: _Psf, projector: Any, results: _Results,
                  metrics: dict[str, Any], timer: Timer) -> None:
    import json

    from lfdeconv.config.run_config import command_line, dump_yaml, provenance
    from lfdeconv.io import write_image, write_psf, write_text, write_volume

    files = {key: outputs.staged(p) for key, p in plan.files.items()}
    overwrite = False  # staged files are new; the set is checked against existing outputs when published
    with timer("write outputs"):
        for p, vol_np, res in zip(map(outputs.staged, plan.volumes), results.volumes, results.summaries):
            write_volume(p, vol_np, voxel_um=psf.voxel_um, depths_um=psf.depths, overwrite=overwrite,
                         metadata={"method": cfg.reconstruction.method, "image": res["image"], "frame": res["frame"]})
        if results.truth is not None:
            write_volume(files["truth"], results.truth.astype(np.float32), voxel_um=psf.voxel_um,
                         depths_um=psf.depths, overwrite=overwrite, metadata={"what": "ground truth (photons per voxel)"})
            write_image(files["image"], results.images[0], pixel_um=psf.pixel_um, overwrite=overwrite,
                        metadata={"what": "simulated light-field image with Poisson noise (photons)"})
        if results.calibration is not None:
            results.calibration.lattice.to_yaml(files["lattice"], overwrite=overwrite)
            write_image(files["rectified"], np.stack(results.images) if len(results.images) > 1 else results.images[0],
                        pixel_um=psf.pixel_um, overwrite=overwrite,
                        metadata={"what": "raw frame(s) rectified onto the lenslet grid (camera units)"
                                  + (", divided by the sensor gain (data.raw.flat: divide)"
                                     if cfg.data.raw.flat == "divide" else ""),
                                  "first_lenslet": list(results.calibration.plan.first_lenslet)})
        if "psf" in files:
            write_psf(files["psf"], projector.H.detach().cpu().numpy(), "H", depths_um=psf.depths, metadata=psf.meta,
                      overwrite=overwrite)
    if "figure" in files:
        _draw_figure(cfg, files["figure"], psf, projector, results, metrics, overwrite, timer)
    metrics["timings_s"] = dict(timer.steps)
    write_text(files["metrics"], json.dumps(metrics, indent=2, default=float) + "\n", overwrite=overwrite)
    extra = {"lattice": results.calibration.lattice.to_dict()} if results.calibration is not None else {}
    prov = provenance(cfg, command=command_line(), outputs=[str(p) for p in plan.paths()], **extra)
    write_text(files["config"], dump_yaml(prov), overwrite=overwrite)


def execute(cfg: Any, *, overwrite: bool = False, quiet: bool = False, resume: bool = False,
            engine: Any = None) -> dict[str, Any]:
    """Run a validated :class:`~lfdeconv.config.RunConfig`; returns the metrics written.

    Every input and output is checked before any work starts: a missing input, an existing output
    (without ``overwrite``), an output folder that cannot be created or written, too little disk
    space for the outputs or too little memory for the PSF stops the run at once. With
    ``output.format: tiff`` the outputs are written to a hidden staging folder and published
    together at the end, so a run that fails leaves none of them. With ``output.format: zarr``
    each volume is written into the store as soon as it is reconstructed (:func:`_execute_series`);
    ``resume`` finishes the frames an earlier run of the same config did not, and ``engine``
    (:class:`lfdeconv.pipeline.series.EngineOptions`) says how the frames run. The torch threads are set
    once, before any work (``cfg.threads``; :mod:`lfdeconv.core.resources`), logged and recorded in the
    metrics (``threads``).
    """
    from lfdeconv.io.atomic import OutputSet
    from lfdeconv.config.schema import ConfigError

    overwrite = overwrite or cfg.output.overwrite
    device = _torch_device(cfg.device)
    _check_inputs(cfg)
    frames = [("", None, None)] if cfg.data.synthetic else _frames(cfg)
    plan = _plan_outputs(cfg, frames)
    engine = engine or _default_engine()
    if engine.weights == "shared" and cfg.psf.transpose != "exact":
        raise ConfigError("--weights shared back-projects with the exact Ht; it needs psf.transpose: exact")
    if plan.store is not None:
        return _execute_series(cfg, frames, plan, device, overwrite, quiet, resume, engine,
                               _set_run_threads(cfg, engine, quiet))
    if resume or dataclasses.replace(engine, weights="both") != _default_engine():
        raise ConfigError("--resume, --workers, --processes, --scheduler and --batch run a series frame by frame "
                          "into a store: set output.format: zarr")
    with OutputSet(plan.paths(), overwrite, _input_paths(cfg)) as outputs:
        metrics = _run(cfg, frames, plan, outputs, device, quiet, engine, _set_run_threads(cfg, engine, quiet))
        outputs.publish()
    say(f"wrote {len(plan.paths())} files to {plan.dir}", quiet)
    return metrics


def _checked_psf(cfg: Any, plan: _OutputPlan, frames: list[tuple[str, str, int | None]], device: Any, engine: Any,
                 timer: Timer, quiet: bool) -> tuple[Any, _Psf]:
    """The run's dtype and PSF: memory and disk checked before the PSF is read or simulated, and a
    simulated PSF to save checked against the free space once its size is known."""
    import torch

    from lfdeconv.io.atomic import check_free_space

    dtype = {"float32": torch.float32, "float64": torch.float64}[cfg.dtype]
    with _psf_source(cfg) as source:
        _check_resources(cfg, plan, frames, source, dtype, device, engine)
        torch.manual_seed(cfg.seed)
        psf = _load_psf(cfg, source, dtype, timer, quiet)
    if source is None and cfg.psf.save:
        check_free_space(plan.dir, psf.H.numel() * psf.H.element_size(), f"psf.save ({cfg.psf.save})")
    return dtype, psf


def _set_run_threads(cfg: Any, engine: Any, quiet: bool) -> tuple[Any, Any]:
    """Set this process's torch threads once, at the start of a run, and log why; returns (choice, cores).

    The cores are read once (the load average before this run adds to it) and shared with the
    workers of a series. Worker threads of a local cluster share this process's threads, so it
    gets their count; worker processes get theirs from :class:`~lfdeconv.pipeline.series.FrameEngine`.
    """
    from lfdeconv.core.resources import choose_threads, set_torch_threads, usable_cores

    cores = usable_cores()
    thread_workers = engine.scheduler is None and engine.workers > 0 and not engine.processes
    choice = choose_threads(cfg.threads, engine.workers if thread_workers else 1, cores)
    set_torch_threads(choice.threads)
    say(choice.describe(), quiet)
    return choice, cores


def _run(cfg: Any, frames: list[tuple[str, str, int | None]], plan: _OutputPlan, outputs: Any, device: Any,
         quiet: bool, engine: Any, threads: tuple[Any, Any] | None = None) -> dict[str, Any]:
    """The work of :func:`execute` once the inputs and outputs are checked; stages every output."""
    timer = Timer()
    dtype, psf = _checked_psf(cfg, plan, frames, device, engine, timer, quiet)
    background = _read_background(cfg, dtype)
    scene, projector = _build_projector(cfg, psf, dtype, device, timer, quiet, engine.weights)
    if cfg.data.synthetic:
        results = _synthetic_data(cfg, psf, projector, background, timer)
    elif cfg.data.raw is not None:
        results, calibration = _raw_data(cfg, frames, scene, timer, quiet)
        background, decided = _raw_model(cfg, projector, scene, calibration, results, background, quiet)
        results.calibration, results.raw_model = calibration, decided
    else:
        results = _read_data(cfg, frames, scene)
    _set_background(projector, scene, background, results.images[0].shape, _background_path(cfg))
    _reconstruct_frames(cfg, frames, projector, results, timer, quiet)
    metrics = _metrics(cfg, psf, projector, results, timer, quiet)
    if threads is not None:
        metrics["threads"] = threads[0].to_dict()
    _write_outputs(cfg, plan, outputs, psf, projector, results, metrics, timer)
    say("times:\n" + timer.table(), quiet)
    return metrics


# ---------------------------------------------------------------------------------------------
# a series written frame by frame into an OME-Zarr store (output.format: zarr)


def _default_engine() -> Any:
    from lfdeconv.pipeline.series import EngineOptions

    return EngineOptions()


@dataclass
class _FrameJob:
    """What a worker needs to reconstruct the frames of a series; sent to each worker once."""

    cfg: Any
    projector: Any
    scene: Any
    calibration: Any = None  # data.raw: the one lattice every frame is rectified with
    flat_divide: _FlatDivide | None = None


def _series_image(job: _FrameJob, path: str, frame: int | None) -> np.ndarray:
    """One frame of the series as the reconstruction takes it: read, rectified (raw), cropped, checked."""
    from lfdeconv.config.schema import ConfigError
    from lfdeconv.pipeline.series import read_series_frame

    img = read_series_frame(path, frame)
    if job.calibration is not None:
        img = _rectify(job.cfg, job.calibration, job.scene, img)
        if job.flat_divide is not None:
            img = job.flat_divide(img)
    else:
        try:
            img = np.asarray(job.scene.crop_image(img))
        except ValueError as exc:
            raise ConfigError(f"scene.roi: {exc}") from exc
    _check_image(img, path, frame, job.cfg)
    return img


def _series_task(job: _FrameJob, items: list[tuple[int, str, str, int | None]]) -> list[dict[str, Any]]:
    """Reconstruct frames ``(t, label, file, frame)`` of a series; one record per frame.

    A frame the data checks refuse (NaN, negative values, an unreadable page) is returned as
    ``{"status": "failed", "reason": ...}`` so that the series goes on. Richardson–Lucy
    reconstructs the other frames of the task together, as one batch ``(B, Y, X)`` (it stops when
    every frame of the batch has met the stop); the gradient method takes them one by one.
    """
    import torch

    from lfdeconv.io.errors import FormatError

    out, ready = [], []
    t0 = time.perf_counter()
    for t, label, path, frame in items:
        try:
            ready.append((t, _series_image(job, path, frame)))
        except (UserError, FormatError) as exc:
            out.append({"t": t, "status": "failed", "reason": " ".join(str(exc).split())})
    batched = job.cfg.reconstruction.method != "gradient"
    groups = [ready] if batched and ready else [[r] for r in ready]
    keep = ("iterations", "stop_reason", "final_nll", "final_loss", "last_rel_change")
    for group in groups:
        images = torch.from_numpy(np.stack([img for _, img in group])).to(job.projector.device)
        vols, summary = _reconstruct(job.projector, images if batched else images[0], job.cfg.reconstruction,
                                     job.cfg.data.clamp_negative, False)
        vols = vols.detach().cpu().numpy().astype(np.float32).reshape(len(group), *vols.shape[-3:])
        seconds = (time.perf_counter() - t0) / len(group)
        for (t, _), vol in zip(group, vols):
            out.append({"t": t, "status": "done", "volume": vol, "seconds": seconds, "batch": len(group),
                        **{k: summary[k] for k in keep if k in summary}})
        t0 = time.perf_counter()
    return out


def _check_series_shapes(cfg: Any, frames: list[tuple[str, str, int | None]]) -> None:
    """Every frame of a series stored as one array must have one shape (read from the headers)."""
    from lfdeconv.config.schema import ConfigError
    from lfdeconv.pipeline.series import frame_name, frame_shape

    key = "data.raw.image" if cfg.data.raw is not None else "data.images"
    first = None
    cache: dict[str, tuple[int, int]] = {}
    for label, path, frame in frames:
        if Path(path).is_dir():
            shape = frame_shape(path, frame)
        else:
            shape = cache.setdefault(path, frame_shape(path, frame))
        if first is None:
            first = (path, frame, shape)
        elif shape != first[2]:
            raise ConfigError(f"{key}: the frames of a series differ in shape: {frame_name(path, frame)} is "
                              f"{shape[0]} x {shape[1]}, {frame_name(first[0], first[1])} is {first[2][0]} x "
                              f"{first[2][1]}; reconstruct frames of each shape in a run of their own")


def _check_series_outputs(cfg: Any, plan: _OutputPlan, overwrite: bool, resume: bool, digest: str,
                          batch: int, weights: str = "both") -> None:
    """Before any work: the store may be created (or resumed), the other outputs written, the folder is writable."""
    import tempfile

    from lfdeconv.io import OutputExistsError, check_output
    from lfdeconv.io.atomic import make_folder, remove_stale_parts
    from lfdeconv.io.zarr_store import MANIFEST, StoreMismatchError, read_journal

    store = plan.store
    if store.exists() and not store.is_dir():
        raise OutputExistsError(f"output {store} is a file; choose another output.volume or output.dir")
    if store.exists() and resume:
        if not (store / MANIFEST).is_file():
            raise StoreMismatchError(f"{store} is not an lfdeconv series store (no {MANIFEST}); choose another "
                                     "output.dir")
        header = read_journal(store / MANIFEST).header
        theirs = header.get("config_hash")
        if theirs != digest:
            raise StoreMismatchError(
                f"{store} was written by another config (hash {str(theirs)[:12]}, this config {digest[:12]}); "
                "resume with the config that wrote it, or pass --overwrite (without --resume) to start again")
        if header.get("weights", "both") != weights:
            raise StoreMismatchError(f"{store} was written with --weights {header.get('weights', 'both')}; resume with "
                                     "the same --weights")
        if header.get("batch", 1) != batch:
            raise StoreMismatchError(f"{store} was written with --batch {header.get('batch', 1)} (frames reconstructed "
                                     f"together); resume with --batch {header.get('batch', 1)}, not {batch}")
    elif store.exists() and not overwrite:
        raise OutputExistsError(f"output {store} already exists; pass --resume to finish its frames or --overwrite "
                                "to start again")
    for p in plan.files.values():
        check_output(p, overwrite or resume, _input_paths(cfg))
    make_folder(plan.dir)
    remove_stale_parts(plan.dir)
    try:
        with tempfile.TemporaryFile(dir=plan.dir):
            pass
    except OSError as exc:
        cls = PermissionError if isinstance(exc, PermissionError) else OSError
        raise cls(f"output folder {plan.dir} is not writable ({exc.strerror or exc}); choose a folder you can "
                  "write to") from exc


def _execute_series(cfg: Any, frames: list[tuple[str, str, int | None]], plan: _OutputPlan, device: Any,
                    overwrite: bool, quiet: bool, resume: bool, engine: Any,
                    threads: tuple[Any, Any] | None = None) -> dict[str, Any]:
    """``output.format: zarr``: each volume goes into the store as soon as it is made; see :func:`execute`.

    The steps: check the frames and the outputs, load the PSF and build the projector once,
    decide the data model (a raw series: the lattice and background from its first frame), open
    or create the store, reconstruct the frames not yet done on the engine and write each as it
    finishes, then write the metrics and the resolved config.
    """
    import lfdeconv

    from lfdeconv.config.schema import to_mapping
    from lfdeconv.pipeline.series import config_hash

    engine = engine or _default_engine()
    digest = config_hash(to_mapping(cfg))
    _check_series_shapes(cfg, frames)
    _check_series_outputs(cfg, plan, overwrite, resume, digest, engine.batch, engine.weights)
    timer = Timer()
    dtype, psf = _checked_psf(cfg, plan, frames, device, engine, timer, quiet)
    background = _read_background(cfg, dtype)
    scene, projector = _build_projector(cfg, psf, dtype, device, timer, quiet, engine.weights)
    job = _FrameJob(cfg, projector, scene)
    if cfg.data.raw is not None:
        first, job.calibration = _raw_data(cfg, frames, scene, timer, quiet, n_frames=1)
        background, decided = _raw_model(cfg, projector, scene, job.calibration, first, background, quiet)
        job.flat_divide = first.flat_divide
        image_shape = first.images[0].shape
    else:
        image_shape = _image_sizes(cfg, frames)[0]
        decided = {}
    _set_background(projector, scene, background, image_shape, _background_path(cfg))
    shape = (projector.n_z, *image_shape)
    with _open_store(cfg, plan, frames, psf, shape, digest, resume, engine) as store:
        records, engine_info = _reconstruct_series(cfg, frames, job, store, engine, timer, quiet,
                                                   None if threads is None else threads[1])
    metrics = {"lfdeconv_version": lfdeconv.__version__, "method": cfg.reconstruction.method,
               "psf_shape": list(projector.H.shape), "depths_um": psf.depths, "voxel_um": list(psf.voxel_um),
               "store": str(plan.store), "config_hash": digest, "engine": engine_info,
               "frames": records}
    if threads is not None:
        metrics["threads"] = threads[0].to_dict()
    if job.calibration is not None:
        metrics["raw"] = {**job.calibration.provenance(), **decided}
    _write_series_files(cfg, plan, metrics, timer, job)
    failed = [r for r in records if r["status"] == "failed"]
    say("times:\n" + timer.table(), quiet)
    say(f"wrote {len(records) - len(failed)} of {len(records)} frames to {plan.store}", quiet)
    if failed:
        raise UserError(f"{len(failed)} of {len(records)} frames failed and are marked failed in "
                        f"{plan.store}/manifest.jsonl; the others are written. First: t={failed[0]['t']}: "
                        f"{failed[0]['reason']}")
    return metrics


@contextlib.contextmanager
def _open_store(cfg: Any, plan: _OutputPlan, frames: list[tuple[str, str, int | None]], psf: _Psf,
                shape: tuple[int, ...], digest: str, resume: bool, engine: Any) -> Iterator[Any]:
    """The store of the series: resumed (same config and shape), or new (replacing an old one with --overwrite)."""
    import lfdeconv

    from lfdeconv.io.zarr_store import VolumeSeriesStore

    sources = [{"label": label, "file": path, "frame": frame} for label, path, frame in frames]
    if resume and plan.store.exists():
        store = VolumeSeriesStore.open_for_resume(plan.store, digest, len(frames), shape)
    else:
        store = VolumeSeriesStore.create(plan.store, len(frames), shape, psf.voxel_um, digest,
                                         lfdeconv.__version__, sources, overwrite=True,
                                         name=Path(cfg.output.volume).stem,
                                         extra={"batch": engine.batch, "weights": engine.weights})
    with store:
        yield store


def _reconstruct_series(cfg: Any, frames: list[tuple[str, str, int | None]], job: _FrameJob, store: Any,
                        engine: Any, timer: Timer, quiet: bool, cores: Any = None) -> tuple[list[dict[str, Any]], Any]:
    """Reconstruct the frames the store lacks on the engine; write each volume into the store as it comes.

    Returns the manifest record of every frame and what the engine was (workers, threads, peak
    memory per worker; None when no frame was left to do). A write that fails (a full disk)
    stops the run with an ``OSError`` naming the frame; the frames written before it stay in the
    store.
    """
    from lfdeconv.pipeline.series import FrameEngine, batches_of

    done = set(store.done_frames())
    # batches are aligned to the series (frames t // B together), and one with a frame missing is
    # redone whole, so that every frame is reconstructed in the same batch as in an uninterrupted run
    batches = [[(t, *frames[t]) for t in group] for group in batches_of(range(len(frames)), engine.batch)
               if any(t not in done for t in group)]
    todo = [item for batch in batches for item in batch]
    if done:
        say(f"resuming {store.path}: {len(done)} of {len(frames)} frames are done, {len(todo)} to (re)do", quiet)

    def records() -> list[dict[str, Any]]:
        return [store.records().get(t, {"t": t, "status": "missing"}) for t in range(len(frames))]

    if not todo:
        return records(), None
    method = {"rl": "Richardson-Lucy", "rl_accelerated": "accelerated Richardson-Lucy",
              "gradient": "gradient"}[cfg.reconstruction.method]
    with FrameEngine(engine, log=lambda m: say(m, quiet), threads=cfg.threads, cores=cores) as runner, \
            progress(None, quiet, "frames", total=len(todo), unit="frame") as bar, \
            timer(f"reconstruct series ({method})"):
        for _, results in runner.map(_series_task, job, batches):
            for rec in results:
                _store_frame(store, rec, frames)
                bar.update(1)
                if rec["status"] == "failed":
                    say(f"frame t={rec['t']} failed: {rec['reason']}", quiet)
                elif bar.disable:  # no progress bar (not a terminal): a line per frame
                    say(f"frame t={rec['t']} ({frames[rec['t']][0] or 'image'}): {rec['iterations']} iterations "
                         f"({rec['stop_reason']}) in {rec['seconds']:.2f} s", quiet)
    info = {"workers": engine.workers, "processes": engine.processes, "scheduler": engine.scheduler,
            "batch": engine.batch, "weights": engine.weights, "torch_threads": runner.threads,
            "torch_threads_reason": runner.threads_reason,
            "peak_rss_bytes": runner.peak_rss}
    return records(), info


def _store_frame(store: Any, rec: dict[str, Any], frames: list[tuple[str, str, int | None]]) -> None:
    """Write one finished frame (or its failure) into the store; a failed write names the frame."""
    t = rec["t"]
    _, path, frame = frames[t]
    info = {"file": path, "frame": frame}
    try:
        if rec["status"] == "failed":
            store.mark_failed(t, rec["reason"], **info)
        else:
            summary = {k: v for k, v in rec.items() if k not in ("t", "status", "volume")}
            store.write_frame(t, rec["volume"], **info, **summary)
    except OSError as exc:
        done = len(store.done_frames())
        raise OSError(f"writing frame t={t} ({path}{'' if frame is None else f', frame {frame}'}) to {store.path} "
                      f"failed ({exc.strerror or exc}); the {done} frames written before it are complete and kept; "
                      "free some space and run again with --resume") from exc


def _write_series_files(cfg: Any, plan: _OutputPlan, metrics: dict[str, Any], timer: Timer, job: _FrameJob) -> None:
    """The metrics and the resolved config beside the store (each written atomically)."""
    import json

    from lfdeconv.config.run_config import command_line, dump_yaml, provenance
    from lfdeconv.io import write_text

    metrics["timings_s"] = dict(timer.steps)
    if job.calibration is not None:
        job.calibration.lattice.to_yaml(plan.files["lattice"], overwrite=True)
    write_text(plan.files["metrics"], json.dumps(metrics, indent=2, default=float) + "\n", overwrite=True)
    extra = {"lattice": job.calibration.lattice.to_dict()} if job.calibration is not None else {}
    prov = provenance(cfg, command=command_line(), outputs=[str(plan.store), *map(str, plan.files.values())],
                      **extra)
    write_text(plan.files["config"], dump_yaml(prov), overwrite=True)
