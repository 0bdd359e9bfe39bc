"""Input checks shared by the lattice fit and the rectification: a 2-D real image, a dark frame."""
from __future__ import annotations

from typing import Any, Union

import numpy as np

__all__ = ["ArrayLike", "CHUNK_ROWS", "as_image", "subtract_dark"]

#: A dark frame: an image, a scalar, or nothing.
ArrayLike = Union[np.ndarray, float, None]

#: Rows of a frame processed at once by the lattice fit and the white-image renderer (bounds memory).
CHUNK_ROWS = 256


def as_image(image: Any, name: str) -> np.ndarray:
    """``image`` as a (Y, X) float64 array; a ``ValueError`` naming ``name`` if not 2-D, real and finite."""
    arr = np.asarray(image)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a 2-D (y, x) image; got shape {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.number) and not np.iscomplexobj(arr)):
        raise ValueError(f"{name} must be real numbers; got dtype {arr.dtype}")
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} has {int((~np.isfinite(arr)).sum())} non-finite pixels")
    return arr


def subtract_dark(image: np.ndarray, dark: ArrayLike, name: str) -> np.ndarray:
    """``image − dark`` (``dark`` a scalar or a (Y, X) image matching ``image``'s last two axes; None: unchanged)."""
    if dark is None:
        return image
    d = np.asarray(dark, dtype=np.float64)
    if d.ndim == 0:
        return image - float(d)
    if d.shape != image.shape[-2:]:
        raise ValueError(f"dark: shape {d.shape} does not match the {name}'s frame {image.shape[-2:]}; "
                         "give a scalar or an image of the same (y, x) size")
    if not np.all(np.isfinite(d)):
        raise ValueError("dark has non-finite pixels")
    return image - d
