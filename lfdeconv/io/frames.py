"""Frames of a data source: a TIFF (one image or a stack ``(t, y, x)``), a folder of TIFFs, a Zarr array.

A run reads its images frame by frame through these functions, so that no more than the frames
in flight are held in memory; the headers alone give the frames and their shapes.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

__all__ = ["TIFF_SUFFIXES", "is_zarr", "series_frames", "read_series_frame", "frame_shape", "frame_name"]

TIFF_SUFFIXES = (".tif", ".tiff")


# ---------------------------------------------------------------------------------------------
# frame sources: a TIFF file, a folder of TIFFs, a Zarr array


def is_zarr(path: Path) -> bool:
    """Whether ``path`` is a Zarr array or group (a folder with Zarr metadata)."""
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
    if is_zarr(p):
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
    if is_zarr(p):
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
    if is_zarr(p):
        return tuple(int(s) for s in _zarr_array(p).shape[-2:])  # type: ignore[return-value]
    if p.is_dir():
        return tuple(int(s) for s in tiff_info(_folder_files(p)[int(frame)]).shape[-2:])  # type: ignore[return-value]
    return tuple(int(s) for s in tiff_info(p).shape[-2:])  # type: ignore[return-value]


def frame_name(path: str | os.PathLike, frame: int | None) -> str:
    """A frame as a person finds it: ``folder/f0003.tif``, ``series.tif, frame 3`` or ``image.tif``."""
    p = Path(path)
    if p.is_dir() and not is_zarr(p):
        return str(_folder_files(p)[int(frame)])
    return str(p) if frame is None else f"{p}, frame {frame}"
