"""The *Reconstruct* and *Series* widgets: a light-field layer reconstructed by the pipeline of ``lfdeconv run``.

Both build a :class:`~lfdeconv.interop.napari.runs.RunRequest` from their fields (the config
schema's options, with its defaults), write the layer as the run's input TIFF in the output
folder and run :func:`lfdeconv.pipeline.execute` in a napari worker thread, with a progress bar
and a cancel button. The output folder then holds what ``lfdeconv run`` writes, ``config.yaml``
included, so ``lfdeconv run OUTPUT/config.yaml --overwrite`` repeats the run. *Reconstruct* adds
the volume (a TIFF); *Series* writes an OME-Zarr store (``output.format: zarr``) and shows it as
it fills in, frame by frame.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from magicgui.widgets import CheckBox, ComboBox, Container, FileEdit, Label, LineEdit, ProgressBar, PushButton, SpinBox

from lfdeconv.config import METHODS, OutputConfig, RawDataConfig, ReconstructionConfig, SceneConfig
from lfdeconv.interop.napari.reader import read_paths, read_store
from lfdeconv.interop.napari.runs import (RunCancelled, RunMonitor, RunRequest, execute_run, parse_background,
                                          parse_depths, result_paths, start_run)

if TYPE_CHECKING:
    import napari

    from lfdeconv.config import RunConfig

__all__ = ["ReconstructWidget", "SeriesWidget", "attempt_run"]


def attempt_run(cfg: "RunConfig", monitor: RunMonitor) -> tuple[dict[str, Any] | None, BaseException | None]:
    """:func:`~lfdeconv.interop.napari.runs.execute_run` in the worker: (metrics, None), or (None, the error).

    The error is returned, not raised, so that the widget reports it (a cancel is no crash).
    """
    try:
        return execute_run(cfg, monitor), None
    except Exception as exc:
        return None, exc


def _pixel_um(layer: Any) -> tuple[float, float] | None:
    """The layer's pixel size (its last two scale entries) where it has one other than 1."""
    scale = tuple(float(s) for s in layer.scale[-2:])
    return None if all(abs(s - 1.0) < 1e-12 for s in scale) else scale


class ReconstructWidget(Container):
    """A light-field layer -> a volume layer, by the run ``lfdeconv run`` would make of the same config."""

    series = False
    title = "light field"

    def __init__(self, viewer: "napari.viewer.Viewer") -> None:
        import napari
        from magicgui.widgets import create_widget

        super().__init__(labels=True)
        self.viewer = viewer
        rc, scene, raw = ReconstructionConfig(), SceneConfig(), RawDataConfig(image="", white="")
        self.image = create_widget(annotation=napari.layers.Image, label=self.title)
        self.raw = CheckBox(value=False, text="raw camera frame (needs its white image)")
        self.white = create_widget(annotation=napari.layers.Image | None, label="white image",
                                   options={"nullable": True})
        self.pixels_per_lenslet = SpinBox(value=raw.pixels_per_lenslet, min=2, max=200, label="pixels per lenslet")
        self.grid = ComboBox(choices=["square", "hex"], value=raw.grid, label="grid")
        self.optics = LineEdit(value="small", label="optics (preset or YAML)")
        self.depths = LineEdit(value="-6, -3, 0, 3, 6", label="depths (µm)")
        self.method = ComboBox(choices=list(METHODS), value=rc.method, label="method")
        self.iterations = SpinBox(value=rc.iterations, min=1, max=100000, label="iterations")
        self.voxels_per_lenslet = SpinBox(value=scene.voxels_per_lenslet or 0, min=0, max=200,
                                          label="voxels per lenslet (0: per pixel)")
        self.background = LineEdit(value=f"{scene.background:g}", label="background (or auto)")
        self.output_dir = FileEdit(mode="d", value=OutputConfig().dir, label="output folder")
        self.overwrite = CheckBox(value=False, text="overwrite outputs")
        self.run_button, self.cancel_button = PushButton(text="Run"), PushButton(text="Cancel", enabled=False)
        self.progress = ProgressBar(value=0, min=0, max=1000, label="progress")
        self.status = Label(value="")
        self.extend([self.image, self.raw, self.white, self.pixels_per_lenslet, self.grid, self.optics, self.depths,
                     self.method, self.iterations, self.voxels_per_lenslet, self.background, self.output_dir,
                     self.overwrite, self.run_button, self.cancel_button, self.progress, self.status])
        self.run_button.changed.connect(self.run)
        self.cancel_button.changed.connect(self.cancel)
        self.monitor: RunMonitor | None = None
        self.worker: Any = None
        self.cfg: "RunConfig | None" = None
        self.error: BaseException | None = None
        self.psf_options: dict[str, Any] | None = None  # psf.simulate.options (not a field; tests set it)
        self._layer: Any = None
        self._shown_frames = 0

    @property
    def running(self) -> bool:
        """Whether a run is in progress."""
        return self.worker is not None

    def request(self) -> RunRequest:
        """The run the fields describe (ValueError naming a bad field)."""
        return RunRequest(optics=self.optics.value.strip(), depths_um=parse_depths(self.depths.value),
                          method=self.method.value, iterations=int(self.iterations.value),
                          voxels_per_lenslet=int(self.voxels_per_lenslet.value) or None,
                          background=parse_background(self.background.value), output_dir=str(self.output_dir.value),
                          overwrite=bool(self.overwrite.value), raw=bool(self.raw.value),
                          pixels_per_lenslet=int(self.pixels_per_lenslet.value), grid=self.grid.value,
                          series=self.series, psf_options=self.psf_options)

    def run(self, *_: Any) -> None:
        """Check the fields, write the input TIFF and start the run in a worker thread."""
        from napari.qt.threading import thread_worker

        if self.running:
            return
        layer, white = self.image.value, self.white.value
        try:
            if layer is None:
                raise ValueError(f"choose the {self.title} layer first")
            request = self.request()
            data = np.asarray(layer.data)
            self.cfg = start_run(request, data, None if white is None else np.asarray(white.data), _pixel_um(layer))
        except Exception as exc:  # a bad field or config: say so, start nothing
            self.status.value, self.error = f"not started: {' '.join(str(exc).split())}", exc
            return
        frames = data.shape[0] if data.ndim == 3 else 1
        self.monitor, self.error, self._layer, self._shown_frames = RunMonitor(frames * request.iterations), None, None, 0
        self._t0 = time.perf_counter()
        self.worker = thread_worker(attempt_run, start_thread=False)(self.cfg, self.monitor)
        self.worker.returned.connect(self._returned)
        self.worker.finished.connect(self._finished)
        self.run_button.enabled, self.cancel_button.enabled = False, True
        self.progress.value, self.status.value = 0, "starting"
        self._timer().start()
        self.worker.start()

    def _timer(self) -> Any:
        """A Qt timer that shows the monitor's progress every 100 ms while the run lasts."""
        from qtpy.QtCore import QTimer

        if not hasattr(self, "_qtimer"):
            self._qtimer = QTimer()
            self._qtimer.setInterval(100)
            self._qtimer.timeout.connect(self._tick)
        return self._qtimer

    def _tick(self) -> None:
        """Show the progress; for a series, the store's frames as they are written."""
        monitor = self.monitor
        if monitor is None:
            return
        self.progress.value = int(1000 * monitor.fraction)
        self.status.value = f"{monitor.stage}: {monitor.frames_done} frame(s), {monitor.done} iterations"
        if self.series and monitor.frames_done > self._shown_frames:
            self._show_store()

    def _show_store(self) -> None:
        """Add the series store as a layer once its first frame is written, then refresh it."""
        store = result_paths(self.cfg)[0]
        if not store.is_dir():
            return
        self._shown_frames = self.monitor.frames_done
        data, kwargs, _ = read_store(store)
        if self._layer is None or self._layer not in self.viewer.layers:
            self._layer = self.viewer.add_image(data, **kwargs)
        else:
            self._layer.contrast_limits = kwargs["contrast_limits"]
            self._layer.metadata = kwargs["metadata"]
            self._layer.refresh()

    def cancel(self, *_: Any) -> None:
        """Stop the run at its next iteration; a cancelled TIFF run writes nothing."""
        if self.monitor is not None:
            self.monitor.cancel()
            self.status.value = "cancelling…"

    def _returned(self, outcome: tuple[dict[str, Any] | None, BaseException | None]) -> None:
        """Add the result as a layer and say where the outputs are, or say why the run stopped."""
        if outcome[1] is not None:
            self._errored(outcome[1])
            return
        if self.series:
            self._show_store()
        else:
            for data, kwargs, _ in read_paths([str(p) for p in result_paths(self.cfg)]):
                self._layer = self.viewer.add_image(data, **kwargs)
        seconds = time.perf_counter() - self._t0
        self.progress.value = 1000
        self.status.value = f"done in {seconds:.1f} s: {Path(self.cfg.output.dir) / self.cfg.output.config}"

    def _errored(self, exc: BaseException) -> None:
        """Say why the run stopped (cancelled, or the error's message)."""
        self.error = exc
        if isinstance(exc, RunCancelled):
            kept = "the frames done are kept in the store" if self.series else "nothing was written"
            self.status.value = f"cancelled; {kept}"
        else:
            self.status.value = f"failed: {' '.join(str(exc).split())}"

    def _finished(self) -> None:
        """The run is over (done, failed or cancelled): the buttons are back."""
        self._timer().stop()
        self.worker = None
        self.run_button.enabled, self.cancel_button.enabled = True, False


class SeriesWidget(ReconstructWidget):
    """A time stack layer ``(t, y, x)`` -> an OME-Zarr store (``output.format: zarr``) that fills in as frames finish."""

    series = True
    title = "time stack"
