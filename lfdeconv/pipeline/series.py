"""Time series: frame sources, the config hash, and the Dask engine that reconstructs frames.

A series is read frame by frame from a multi-page TIFF ``(t, y, x)``, a folder of TIFF images
(one frame each, in name order) or a Zarr array ``(t, y, x)``; no more than the frames in flight
are held in memory. Frames are independent, so they are tasks on a ``dask.distributed`` cluster:
a :class:`~distributed.LocalCluster` on this machine by default (threads or processes), or an
existing cluster given by its scheduler address. The reconstruction context (the projector with
its PSF) is sent to each worker once (scattered) and reused by every frame it runs.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

__all__ = ["EngineOptions", "FrameEngine", "config_hash", "series_frames", "read_series_frame", "frame_shape", "frame_name",
           "peak_rss_bytes",
           "TIFF_SUFFIXES"]

log = logging.getLogger("lfdeconv.pipeline.series")

TIFF_SUFFIXES = (".tif", ".tiff")


# ---------------------------------------------------------------------------------------------
# frame sources: a TIFF file, a folder of TIFFs, a Zarr array


def _is_zarr(path: Path) -> bool:
    return path.is_dir() and any((path / m).is_file() for m in (".zarray", ".zgroup", "zarr.json"))


def _zarr_array(path: Path) -> Any:
    """The Zarr array at ``path`` (a group holding one array, or the array itself), opened read-only."""
    import zarr

    from lfdeconv.io.errors import FormatError

    node = zarr.open(str(path), mode="r")
    if isinstance(node, zarr.Group):
        arrays = list(node.array_keys())
        if len(arrays) != 1:
            raise FormatError(f"{path}: a Zarr group with arrays {arrays}; give the path of the one array to read "
                              "(e.g. {path}/0)")
        node = node[arrays[0]]
    if node.ndim not in (2, 3):
        raise FormatError(f"{path}: expected a Zarr array (y, x) or (t, y, x), got shape {node.shape}")
    return node


def _folder_files(path: Path) -> list[Path]:
    from lfdeconv.io.errors import FormatError

    files = sorted(p for p in path.iterdir() if p.suffix.lower() in TIFF_SUFFIXES and not p.name.startswith("."))
    if not files:
        raise FormatError(f"{path} is a folder without TIFF images (*.tif, *.tiff) and not a Zarr array; give a "
                          "folder of frames, a TIFF file or a Zarr array")
    return files


def series_frames(path: str | os.PathLike, frames: Sequence[int] | None = None) -> list[int | None]:
    """The frames of a data source to reconstruct, from headers alone.

    ``[None]`` for a single image (a 2-D TIFF or Zarr array); else the 0-based frame numbers of a
    time series (a 3-D TIFF or Zarr array, or a folder of TIFFs): all of them, or ``frames`` once
    checked (IndexError for frames the source does not hold).
    """
    from lfdeconv.io import image_frames
    from lfdeconv.io.tiff import select_frames

    p = Path(path)
    if _is_zarr(p):
        arr = _zarr_array(p)
        if arr.ndim == 2:
            if frames is not None:
                raise IndexError(f"{p} is a single image (y, x) with no frames to select")
            return [None]
        return select_frames(int(arr.shape[0]), frames, p)
    if p.is_dir():
        return select_frames(len(_folder_files(p)), frames, p)
    return image_frames(p, frames)


def read_series_frame(path: str | os.PathLike, frame: int | None) -> np.ndarray:
    """One image (Y, X) of a data source; ``frame`` as returned by :func:`series_frames`."""
    from lfdeconv.io import read_frame, read_image
    from lfdeconv.io.errors import FormatError

    p = Path(path)
    if _is_zarr(p):
        arr = _zarr_array(p)
        return np.asarray(arr[...] if frame is None else arr[int(frame)])
    if p.is_dir():
        f = _folder_files(p)[int(frame)]
        image = read_image(f)[0]
        if image.ndim != 2:
            raise FormatError(f"{f}: a frame of the folder {p} must be one image (y, x), got {image.shape}")
        return image
    return read_frame(p, frame)


def frame_shape(path: str | os.PathLike, frame: int | None) -> tuple[int, int]:
    """(Y, X) of one frame, from the headers (a folder's frames may differ: each file is asked)."""
    from lfdeconv.io import tiff_info

    p = Path(path)
    if _is_zarr(p):
        return tuple(int(s) for s in _zarr_array(p).shape[-2:])  # type: ignore[return-value]
    if p.is_dir():
        return tuple(int(s) for s in tiff_info(_folder_files(p)[int(frame)]).shape[-2:])  # type: ignore[return-value]
    return tuple(int(s) for s in tiff_info(p).shape[-2:])  # type: ignore[return-value]


def frame_name(path: str | os.PathLike, frame: int | None) -> str:
    """A frame as a person finds it: ``folder/f0003.tif``, ``series.tif, frame 3`` or ``image.tif``."""
    p = Path(path)
    if p.is_dir() and not _is_zarr(p):
        return str(_folder_files(p)[int(frame)])
    return str(p) if frame is None else f"{p}, frame {frame}"


# ---------------------------------------------------------------------------------------------
# the config hash


def config_hash(mapping: dict[str, Any]) -> str:
    """SHA-256 (hex) of what decides the volumes of a run: its config mapping without ``output`` and ``threads``.

    ``mapping`` is :func:`lfdeconv.config.schema.to_mapping` of a run config. Where the outputs go, what
    else is written beside them and the torch threads (like ``--workers``) are not part of the
    hash, so a series can be resumed on another machine.
    """
    decisive = {k: v for k, v in mapping.items() if k not in ("output", "threads")}
    return hashlib.sha256(json.dumps(decisive, sort_keys=True, default=str).encode("utf-8")).hexdigest()


# ---------------------------------------------------------------------------------------------
# the engine


@dataclass(frozen=True)
class EngineOptions:
    """How the frames of a series run.

    workers : workers of the local cluster (0: in this process, without Dask).
    processes : worker processes instead of threads of this process (local cluster only).
    scheduler : address of an existing ``dask.distributed`` scheduler (``tcp://host:8786``);
        ``workers`` and ``processes`` are then the cluster's business.
    batch : frames per task (reconstructed together as a batch ``(B, Y, X)``).
    weights : the projector's memory mode (:class:`lfdeconv.LightFieldProjector`): ``"both"``
        polyphase weights, or the forward one ``"shared"`` both ways (any run, not only a series).
    """

    workers: int = 1
    processes: bool = False
    scheduler: str | None = None
    batch: int = 1
    weights: str = "both"

    def __post_init__(self) -> None:
        from lfdeconv.config.schema import ConfigError

        if self.workers < 0:
            raise ConfigError(f"--workers: a whole number >= 0 (0: no Dask, in this process), got {self.workers}")
        if self.batch < 1:
            raise ConfigError(f"--batch: frames per task, a whole number >= 1, got {self.batch}")
        if self.weights not in ("both", "shared"):
            raise ConfigError(f"--weights: 'both' or 'shared', got {self.weights!r}")


def _run_task(func: Callable[[Any, Any], Any], context: Any, threads: int, items: Any) -> Any:
    from lfdeconv.core.resources import set_torch_threads

    set_torch_threads(threads)  # once per worker process (a thread worker shares its process's)
    return func(context, items)


class FrameEngine:
    """Runs ``func(context, items)`` for every batch of items, on Dask or in this process.

    ::

        with FrameEngine(options, log=print) as engine:
            for items, result in engine.map(func, context, batches):
                ...

    The context is scattered to every worker once (``broadcast``); results come back in the
    order they finish. Torch threads per worker are set so that workers × threads do not exceed
    the cores of this machine (local cluster; ``cores``, default
    :func:`lfdeconv.core.resources.usable_cores`), or to ``threads`` where that is a number, and
    reported through ``log``.
    """

    def __init__(self, options: EngineOptions, log: Callable[[str], None] = log.info, *,
                 threads: int | str = "auto", cores: Any = None) -> None:
        self.options = options
        self._log = log
        self._requested = threads
        self._cores = cores
        self._stack = contextlib.ExitStack()
        self.client: Any = None
        self.threads = 1
        self.threads_reason = ""  # why that many (the log line's words)
        self.peak_rss: dict[str, int] = {}  # worker -> peak resident memory (bytes), once the engine closes

    def __enter__(self) -> "FrameEngine":
        opt = self.options
        if opt.scheduler is None and opt.workers == 0:
            import torch

            self.threads = torch.get_num_threads()
            self.threads_reason = "this process's torch threads"
            self._log(f"engine: this process, {self.threads} torch threads")
            return self
        from distributed import Client, LocalCluster

        logging.getLogger("distributed").setLevel(logging.ERROR)
        try:
            if opt.scheduler is not None:
                self.client = self._stack.enter_context(Client(opt.scheduler, timeout="30s"))
                info = self.client.scheduler_info(n_workers=-1) if _takes_n_workers(self.client) else \
                    self.client.scheduler_info()
                workers = info.get("workers", {})
                cores = sum(int(w.get("nthreads", 1)) for w in workers.values()) or 1
                # each worker thread runs one frame; cluster workers are sized by their launcher
                self.threads = 1 if self._requested == "auto" else int(self._requested)
                self.threads_reason = ("one per task: the cluster's workers are sized by their launcher"
                                       if self._requested == "auto" else f"threads: {self._requested} in the config")
                self._log(f"engine: scheduler {opt.scheduler}, {len(workers)} workers, {cores} worker threads, "
                          f"{self.threads} torch thread{'s' * (self.threads != 1)} per task")
            else:
                from lfdeconv.core.resources import choose_threads

                choice = choose_threads(self._requested, opt.workers, self._cores)
                self.threads, self.threads_reason = choice.threads, choice.reason
                # worker processes start their thread pools at this size: the nanny's default is 1, and
                # torch.set_num_threads raising the count later makes small parallel ops (a log over an
                # image) several hundred times slower
                env = {k: str(self.threads) for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
                cluster = self._stack.enter_context(LocalCluster(
                    n_workers=opt.workers, threads_per_worker=1, processes=opt.processes, dashboard_address=":0",
                    silence_logs=logging.ERROR, **({"env": env} if opt.processes else {})))
                self.client = self._stack.enter_context(Client(cluster))
                kind = "worker processes" if opt.processes else "worker threads"
                self._log(f"engine: local Dask cluster, {opt.workers} {kind} x {self.threads} torch threads each "
                          f"({choice.reason})")
        except BaseException:
            self._stack.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            if self.client is None:
                self.peak_rss = {"this process": peak_rss_bytes()}
            elif exc[0] is None:
                self.peak_rss = {str(k): int(v) for k, v in self.client.run(peak_rss_bytes).items()}
        finally:
            self._stack.close()

    def map(self, func: Callable[[Any, Any], Any], context: Any, batches: Sequence[Any]) -> Iterator[tuple[Any, Any]]:
        """Yield ``(items, func(context, items))`` for each batch, as they finish."""
        if self.client is None:
            for items in batches:
                yield items, func(context, items)
            return
        from distributed import as_completed

        ctx = self.client.scatter(context, broadcast=True, hash=False)
        futures = {self.client.submit(_run_task, func, ctx, self.threads, items, pure=False): items
                   for items in batches}
        try:
            for fut in as_completed(futures):
                yield futures[fut], fut.result()
        finally:
            for fut in futures:
                fut.cancel()


def peak_rss_bytes() -> int:
    """The peak resident memory of this process (bytes), 0 where unknown.

    Linux's ``VmHWM`` (the high-water mark of this process's own memory; ``ru_maxrss`` would
    carry over the parent's peak into a spawned worker), else ``getrusage`` (macOS).
    """
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        import resource
        import sys

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return int(peak) * (1 if sys.platform == "darwin" else 1024)
    except (ImportError, OSError):
        return 0


def _takes_n_workers(client: Any) -> bool:
    import inspect

    return "n_workers" in inspect.signature(client.scheduler_info).parameters


def batches_of(items: Sequence[Any], size: int) -> list[list[Any]]:
    """``items`` in consecutive lists of ``size`` (the last may be shorter)."""
    return [list(items[i:i + size]) for i in range(0, len(items), size)]
