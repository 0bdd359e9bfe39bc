"""Runs started from napari: the run-config mapping of a widget's values, progress and cancelling.

No Qt here: :func:`run_mapping` builds the same mapping a YAML file holds, :func:`start_run`
writes the layer's data as the run's input TIFF and validates the config
(:func:`lfdeconv.config.config_from_mapping`), and :func:`execute_run` runs it with
:func:`lfdeconv.pipeline.execute`, so a run writes the outputs and the ``config.yaml`` of
``lfdeconv run`` (which reruns it). :class:`RunMonitor` counts iterations for a progress bar
and stops a run at the next iteration once cancelled; a cancelled run raises
:class:`RunCancelled` and, like any failed run, publishes no TIFF output.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from lfdeconv.config import RunConfig, config_from_mapping
from lfdeconv.pipeline.context import Stages

__all__ = ["RunCancelled", "RunMonitor", "RunRequest", "execute_run", "parse_depths", "parse_background",
           "result_paths", "run_mapping", "start_run", "INPUT_NAME", "WHITE_NAME"]

#: the file names, in the output folder, of the layer data a run reads
INPUT_NAME, WHITE_NAME = "input.tif", "white.tif"


class RunCancelled(Exception):
    """The run was cancelled from napari (at the next iteration or stage)."""


def parse_depths(text: str) -> list[float]:
    """``"-6, -3, 0, 3, 6"`` (commas or spaces, brackets allowed) -> depths in µm; ValueError naming the text."""
    parts = text.replace("[", " ").replace("]", " ").replace(",", " ").split()
    try:
        depths = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"depths: {text!r} is not a list of numbers (µm), e.g. -6, -3, 0, 3, 6") from None
    if not depths:
        raise ValueError("depths: give at least one depth in µm, e.g. -6, -3, 0, 3, 6")
    return depths


def parse_background(text: str) -> float | str:
    """``scene.background`` from a text field: a number, or ``auto`` (raw frames)."""
    text = text.strip()
    if text.lower() == "auto":
        return "auto"
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"background: {text!r} is not a number or 'auto'") from None


@dataclass(frozen=True)
class RunRequest:
    """What a Reconstruct or Series widget asks for: the config schema's options, with its defaults.

    optics : a preset name (``small``, ``lfm_10x_na03``, ...) or an optics YAML file.
    depths_um, method, iterations, background : ``scene.depths_um``, ``reconstruction.method``,
        ``reconstruction.iterations``, ``scene.background``.
    voxels_per_lenslet : ``scene.voxels_per_lenslet``; 0 (or None): one voxel per pixel.
    output_dir, overwrite : ``output.dir``, ``output.overwrite``.
    raw : reconstruct a raw camera frame with its white image (``data.raw``, rectified to
        ``pixels_per_lenslet`` on a ``grid`` lattice), instead of a rectified image (``data.images``).
    series : ``output.format: zarr`` (an OME-Zarr store filled frame by frame) instead of TIFFs.
    psf_options : ``psf.simulate.options`` (for example ``support_threshold``).
    """

    optics: str = "small"
    depths_um: Sequence[float] = (-6.0, -3.0, 0.0, 3.0, 6.0)
    method: str = "rl"
    iterations: int = 30
    voxels_per_lenslet: int | None = None
    background: float | str = 0.0
    output_dir: str = "runs/napari"
    overwrite: bool = False
    raw: bool = False
    pixels_per_lenslet: int = 15
    grid: str = "square"
    series: bool = False
    psf_options: dict[str, Any] | None = None


def _optics(text: str) -> str:
    """A preset name as it is, an existing file as an absolute path."""
    p = Path(text).expanduser()
    return str(p.resolve()) if p.is_file() else text


def run_mapping(request: RunRequest, image: str, white: str | None = None) -> dict[str, Any]:
    """The run-config mapping (as a YAML file holds it) of ``request`` for the input TIFF ``image``."""
    simulate: dict[str, Any] = {"optics": _optics(request.optics)}
    if request.psf_options:
        simulate["options"] = dict(request.psf_options)
    scene: dict[str, Any] = {"depths_um": [float(d) for d in request.depths_um], "background": request.background}
    if request.voxels_per_lenslet:
        scene["voxels_per_lenslet"] = int(request.voxels_per_lenslet)
    if request.raw:
        if white is None:
            raise ValueError("a raw frame needs its white image (data.raw.white)")
        data: dict[str, Any] = {"raw": {"image": image, "white": white, "grid": request.grid,
                                        "pixels_per_lenslet": int(request.pixels_per_lenslet)}}
    else:
        data = {"images": [image]}
    output: dict[str, Any] = {"dir": str(Path(request.output_dir).expanduser().resolve()),
                              "overwrite": bool(request.overwrite)}
    if request.series:
        output["format"] = "zarr"
    return {"psf": {"simulate": simulate}, "scene": scene,
            "reconstruction": {"method": request.method, "iterations": int(request.iterations)},
            "data": data, "output": output}


def start_run(request: RunRequest, image: np.ndarray, white: np.ndarray | None = None,
              pixel_um: Sequence[float] | None = None) -> RunConfig:
    """Write the layer data as the run's input TIFFs in the output folder and return the validated config.

    ``image`` is ``(y, x)`` or, for a series, ``(t, y, x)``; ``white`` the white image of a raw
    frame; ``pixel_um`` the layer's pixel size, recorded in the TIFF.
    """
    from lfdeconv.io import write_image

    image = np.asarray(image)
    if image.ndim not in (2, 3) or (request.series and image.ndim != 3):
        want = "a time stack (t, y, x)" if request.series else "an image (y, x) or a time stack (t, y, x)"
        raise ValueError(f"the light-field layer has shape {image.shape}; give {want}")
    out = Path(request.output_dir).expanduser().resolve()
    out.mkdir(parents=True, exist_ok=True)
    image_path = write_image(out / INPUT_NAME, image, pixel_um=pixel_um, overwrite=True)
    white_path = None
    if request.raw and white is not None:
        white_path = write_image(out / WHITE_NAME, np.asarray(white), pixel_um=pixel_um, overwrite=True)
    mapping = run_mapping(request, str(image_path), None if white_path is None else str(white_path))
    return config_from_mapping(mapping, base_dir=out, source="napari")


class RunMonitor:
    """Progress of a run for a progress bar, and its cancel switch; shared by the worker and the widget.

    ``total`` iterations are expected (frames × iterations); ``done`` counts the projections made
    so far (one per iteration), ``frames_done`` the frames reconstructed, ``stage`` names the step.
    """

    def __init__(self, total: int = 1) -> None:
        self.total = max(1, int(total))
        self.done = 0
        self.frames_done = 0
        self.stage = "starting"
        self._cancel = threading.Event()

    @property
    def cancelled(self) -> bool:
        """Whether :meth:`cancel` was called."""
        return self._cancel.is_set()

    def cancel(self) -> None:
        """Ask the run to stop at its next iteration (or stage)."""
        self._cancel.set()

    def check(self) -> None:
        """Raise :class:`RunCancelled` once cancelled."""
        if self._cancel.is_set():
            raise RunCancelled("cancelled")

    @property
    def fraction(self) -> float:
        """The share of the expected iterations done, 0 … 1."""
        return min(1.0, self.done / self.total)

    def stages(self) -> Stages:
        """The run's default stages, wrapped so that they report progress and stop when cancelled."""
        base = Stages()

        def load_psf(*args: Any, **kwargs: Any) -> Any:
            self.check()
            self.stage = "PSF"
            psf = base.load_psf(*args, **kwargs)
            self.check()
            self.stage = "reconstructing"
            return psf

        def reconstruct(projector: Any, image: Any, *args: Any) -> tuple[Any, dict]:
            self.check()
            with _counted(projector, self):
                result = base.reconstruct(projector, image, *args)
            self.frames_done += 1 if image.ndim == 2 else int(image.shape[0])
            return result

        return Stages(load_psf=load_psf, reconstruct=reconstruct)


class _counted:
    """Counts the projector's forward projections (one per iteration) and stops them once cancelled."""

    def __init__(self, projector: Any, monitor: RunMonitor) -> None:
        self.projector, self.monitor = projector, monitor

    def __enter__(self) -> "_counted":
        forward: Callable[..., Any] = self.projector.forward_project
        monitor = self.monitor

        def counted(*args: Any, **kwargs: Any) -> Any:
            monitor.check()
            out = forward(*args, **kwargs)
            monitor.done += 1
            return out

        self.projector.forward_project = counted  # an instance attribute: the class's method is untouched
        return self

    def __exit__(self, *exc: object) -> None:
        del self.projector.forward_project


def execute_run(cfg: RunConfig, monitor: RunMonitor) -> dict[str, Any]:
    """Run ``cfg`` as ``lfdeconv run`` does (a series in this process, frame by frame); returns the metrics."""
    from lfdeconv.pipeline import execute
    from lfdeconv.pipeline.engine import EngineOptions

    engine = EngineOptions(workers=0) if cfg.output.format == "zarr" else None
    metrics = execute(cfg, quiet=True, engine=engine, stages=monitor.stages())
    monitor.stage = "done"
    monitor.done = monitor.total
    return metrics


def result_paths(cfg: RunConfig) -> list[Path]:
    """What a run writes as its volumes: the series store (``output.format: zarr``), else the TIFFs."""
    from lfdeconv.pipeline.inputs import plan_frames, plan_outputs

    plan = plan_outputs(cfg, plan_frames(cfg))
    return [plan.store] if plan.store is not None else list(plan.volumes)
