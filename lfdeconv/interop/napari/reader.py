"""The plugin's reader: lfdeconv's OME-Zarr series stores and its volume and image TIFFs.

Every layer carries the voxel (or pixel) size in µm as its scale: ``(t, z, y, x)`` for a series
store (the store's OME-NGFF scale, 1 per frame along t), ``(z, y, x)`` for a volume TIFF and
``(y, x)`` (``(t, y, x)`` for a time series) for an image TIFF with a calibration. A volume with
evenly spaced depths is placed at its first depth, so napari's z axis reads in µm.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable

import numpy as np

__all__ = ["napari_get_reader", "read_paths", "read_store", "read_tiff"]

LayerData = tuple[Any, dict[str, Any], str]


def napari_get_reader(path: str | list[str]) -> Callable[[Any], list[LayerData]] | None:
    """The reader for ``path`` (a store folder or a TIFF, or a list of them), or None when it is not one of ours."""
    paths = [path] if isinstance(path, (str, Path)) else list(path)
    if not paths or not all(_kind(p) for p in paths):
        return None
    return read_paths


def _kind(path: str | Path) -> str | None:
    """``"store"`` for an lfdeconv series store, ``"tiff"`` for a TIFF file, else None."""
    p = Path(path)
    if p.is_dir() and (p / "0").is_dir() and ((p / ".zattrs").is_file() or (p / "manifest.jsonl").is_file()):
        return "store"
    if p.is_file() and p.suffix.lower() in (".tif", ".tiff"):
        return "tiff"
    return None


def read_paths(path: str | list[str]) -> list[LayerData]:
    """Layer data tuples for every path (see the module docstring)."""
    paths = [path] if isinstance(path, (str, Path)) else list(path)
    return [read_store(p) if _kind(p) == "store" else read_tiff(p) for p in paths]


def _store_scale(path: Path) -> list[float]:
    """The ``(t, z, y, x)`` scale of a store's first dataset (OME-NGFF 0.4), 1 where it records none."""
    try:
        attrs = json.loads((path / ".zattrs").read_text(encoding="utf-8"))
        for transform in attrs["multiscales"][0]["datasets"][0]["coordinateTransformations"]:
            if transform.get("type") == "scale":
                return [float(s) for s in transform["scale"]]
    except (OSError, KeyError, IndexError, TypeError, ValueError):
        pass
    return [1.0, 1.0, 1.0, 1.0]


def _done_frames(path: Path) -> list[int]:
    """The frames the store's manifest records as done (the store may still be filling in)."""
    try:
        from lfdeconv.io.zarr_store import MANIFEST, read_journal

        records = read_journal(path / MANIFEST).records
    except (OSError, ValueError):
        return []
    return sorted(t for t, rec in records.items() if rec.get("status") == "done")


def read_store(path: str | Path) -> LayerData:
    """A series store ``(t, z, y, x)`` as one image layer, read lazily (frames not yet written are NaN)."""
    import zarr

    path = Path(path)
    array = zarr.open_array(str(path / "0"), mode="r")
    done = _done_frames(path)
    kwargs: dict[str, Any] = {"name": path.stem, "scale": _store_scale(path),
                              "metadata": {"path": str(path), "done_frames": done}}
    if done:  # contrast from a finished frame (an unwritten frame is all NaN)
        first = np.asarray(array[done[0]])
        lo, hi = float(np.nanmin(first)), float(np.nanmax(first))
        kwargs["contrast_limits"] = [lo, hi if hi > lo else lo + 1.0]
    else:
        kwargs["contrast_limits"] = [0.0, 1.0]
    return array, kwargs, "image"


def read_tiff(path: str | Path) -> LayerData:
    """A volume TIFF ``(z, y, x)`` or an image TIFF ``(y, x)`` / ``(t, y, x)`` as an image layer with its scale."""
    from lfdeconv.io import read_image, read_volume, tiff_info

    path = Path(path)
    info = tiff_info(path)
    kwargs: dict[str, Any] = {"name": path.stem, "metadata": {"path": str(path), **info.metadata}}
    if "Z" in info.axes or info.metadata.get("axes") == "ZYX":
        data, info = read_volume(path)
        if info.spacing_um is not None:
            kwargs["scale"] = list(info.spacing_um)
            depths = np.asarray(info.depths_um if info.depths_um else [], dtype=float)
            if len(depths) > 1 and np.allclose(np.diff(depths), info.spacing_um[0], rtol=1e-4):
                kwargs["translate"] = [float(depths[0]), 0.0, 0.0]
        return data, kwargs, "image"
    data, info = read_image(path)
    if info.spacing_um is not None:
        kwargs["scale"] = ([1.0] if data.ndim == 3 else []) + list(info.spacing_um)
    return data, kwargs, "image"
