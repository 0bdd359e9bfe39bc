"""PSF file formats and layout: the axes, the format record, MATLAB's axis orders, ``CAindex``.

In memory a PSF ``H`` or a transposed PSF ``Ht`` is a 5-D array ``(n_z, n_y, n_x, n_t, n_s)``
(depth, class row, class column, kernel row, kernel column; docs/theory.md#layout). On disk:

- **npz** (uncompressed, so it can be memory-mapped): the array under the name ``H`` or ``Ht``,
  ``depths_um`` when known, and ``lfdeconv_meta``, a JSON text recording the axes, the shape and
  which of H and Hᵀ the file holds.
- **npy** (read only): a bare array ``(n_z, n_y, n_x, n_t, n_s)`` as ``np.save`` writes it, taken
  to be ``H`` unless the reader asks for ``Ht``; it records no depths and no voxel size.
- **TIFF**: a tifffile "shaped" TIFF of ``n_z·n_y·n_x`` pages of ``(n_t, n_s)``; the same JSON
  record sits in the ImageDescription. Uncompressed and contiguous, so it can be memory-mapped.
- **MATLAB .mat**: variables ``H``, ``Ht`` (MATLAB order ``(kernel_row, kernel_col, class_row,
  class_col, z)``) and ``CAindex`` (``n_z × 2``, 1-based inclusive kernel crop range per depth,
  the same range for rows and columns) as Prevedel et al.'s code writes them, in v5 (scipy.io) or
  v7.3 (HDF5, where h5py sees every axis reversed). ``CAindex`` is honoured when reading: depth
  ``z`` uses only the kernel window ``CAindex(z,1):CAindex(z,2)``, centred as MATLAB's
  ``conv2(..., 'same')`` centres it.

:func:`open_psf` gives depth-by-depth access (memory-mapped where the format allows) for PSFs
larger than memory; :class:`PSFWriter` writes depth by depth, atomically.

This module holds what reading (:mod:`lfdeconv.io.psf_files`) and writing
(:mod:`lfdeconv.io.psf_write`) share.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from lfdeconv.core.psf import PSF_AXES
from lfdeconv.io.atomic import PathLike
from lfdeconv.io.errors import FormatError

__all__ = [
    "PSF_AXES", "HT_AXES", "KINDS", "META_KEY", "FORMAT_NAME", "FORMAT_VERSION", "MAT_V5_LIMIT", "FROM_MATLAB",
    "TO_MATLAB", "H5_SWAP", "psf_format", "psf_read_format", "psf_axes", "check_kind", "pad_to_5d", "parse_ca_index", "honour_ca",
    "kernel_bounding_box", "ca_index_from_support",
]

HT_AXES = ("z", "pixel_class_y", "pixel_class_x", "kernel_y", "kernel_x")
KINDS = ("H", "Ht")
#: Name of the npz member that holds the JSON format record.
META_KEY = "lfdeconv_meta"
#: The format record's ``format`` and ``format_version``.
FORMAT_NAME = "lfdeconv-psf"
FORMAT_VERSION = 1
MAT_V5_LIMIT = 2**31 - 1024  # bytes per variable a v5 MAT-file can hold

# MATLAB order (kernel_row, kernel_col, class_row, class_col, z) <-> ours (docs/theory.md#layout).
FROM_MATLAB = (4, 2, 3, 0, 1)
TO_MATLAB = (3, 4, 1, 2, 0)
# h5py reverses all axes: (z, class_col, class_row, kernel_col, kernel_row) <-> ours.
H5_SWAP = (0, 2, 1, 4, 3)


def psf_format(path: PathLike) -> str:
    """The PSF format of ``path`` from its extension (and, for .mat, its contents).

    Returns one of ``"npz"``, ``"tiff"``, ``"mat5"``, ``"mat73"`` (``"mat"`` for a .mat that does
    not exist yet).
    """
    suffix = Path(path).suffix.lower()
    if suffix == ".npz":
        return "npz"
    if suffix in (".tif", ".tiff"):
        return "tiff"
    if suffix == ".mat":
        if not Path(path).exists():
            return "mat"
        import h5py

        return "mat73" if h5py.is_hdf5(path) else "mat5"
    if suffix == ".npy":
        raise FormatError(f"{path}: a PSF is written as .npz (which also records H or Ht, the axes and the depths), "
                          ".tif/.tiff or .mat, not .npy; .npy files are only read")
    raise FormatError(f"{path}: unknown PSF file type {suffix!r}; use .npz, .tif/.tiff or .mat")


def psf_read_format(path: PathLike) -> str:
    """The format of a PSF file to read: those of :func:`psf_format`, and ``"npy"`` for a bare ``.npy`` array."""
    if Path(path).suffix.lower() == ".npy":
        return "npy"
    try:
        return psf_format(path)
    except FormatError:
        raise FormatError(f"{path}: unknown PSF file type {Path(path).suffix.lower()!r}; use .npz, .npy, "
                          ".tif/.tiff or .mat") from None


def psf_axes(kind: str) -> tuple[str, ...]:
    """The axis names of a ``kind`` (``"H"``: :data:`PSF_AXES`, ``"Ht"``: :data:`HT_AXES`)."""
    return PSF_AXES if kind == "H" else HT_AXES


def check_kind(kind: str | None, allow_none: bool = True) -> None:
    """A ``ValueError`` unless ``kind`` is ``"H"`` or ``"Ht"`` (or None, when ``allow_none``)."""
    if kind is None and allow_none:
        return
    if kind not in KINDS:
        raise ValueError(f"kind must be 'H' or 'Ht'; got {kind!r}")


def pad_to_5d(shape: tuple[int, ...], path: PathLike, name: str, leading: bool) -> tuple[int, ...]:
    """MATLAB drops trailing singleton dimensions (leading ones as h5py sees them); restore them."""
    if len(shape) > 5 or len(shape) < 2:
        raise FormatError(f"{path}: variable {name} has {len(shape)} dimensions {shape}; a Prevedel-style PSF has 5 "
                          "(kernel_row, kernel_col, class_row, class_col, z)")
    pad = (1,) * (5 - len(shape))
    return pad + tuple(shape) if leading else tuple(shape) + pad


def parse_ca_index(ca: np.ndarray, n_z: int, n_t: int, n_s: int, path: PathLike) -> tuple[tuple[int, int], ...]:
    """MATLAB ``CAindex`` (n_z × 2, 1-based inclusive) -> 0-based half-open (start, stop) per depth."""
    ca = np.asarray(ca)
    if ca.ndim == 1 and ca.size == 2 and n_z == 1:
        ca = ca.reshape(1, 2)
    if ca.ndim == 2 and ca.shape == (2, n_z) and n_z != 2:
        ca = ca.T
    if ca.ndim != 2 or ca.shape != (n_z, 2):
        raise FormatError(f"{path}: CAindex has shape {ca.shape}; expected ({n_z}, 2), one 1-based [first, last] "
                          "kernel range per depth")
    if not np.all(np.isfinite(ca)) or not np.all(ca == np.round(ca)):
        raise FormatError(f"{path}: CAindex must hold whole numbers; got {ca.tolist()}")
    out = []
    for z, (first, last) in enumerate(ca.astype(np.int64)):
        if not (1 <= first <= last <= min(n_t, n_s)):
            raise FormatError(f"{path}: CAindex row {z + 1} is [{first}, {last}]; it must satisfy "
                              f"1 <= first <= last <= {min(n_t, n_s)} (the kernel size)")
        out.append((int(first) - 1, int(last)))
    return tuple(out)


def honour_ca(depth: np.ndarray, window: tuple[int, int], z: int, path: PathLike) -> np.ndarray:
    """Keep only the kernel window ``window`` of one depth (n_y, n_x, n_t, n_s), re-centred.

    MATLAB's ``conv2(..., 'same')`` centres a kernel of length L at index L // 2 (0-based); the
    window's centre is moved onto the full kernel's centre n // 2. Returns the input itself when
    the window is the whole kernel.
    """
    start, stop = window
    n_t, n_s = depth.shape[-2:]
    if start == 0 and stop >= n_t and stop >= n_s:
        return depth
    length = stop - start
    out = np.zeros_like(depth)
    for axis_len, name in ((n_t, "rows"), (n_s, "columns")):
        offset = axis_len // 2 - length // 2
        if offset < 0 or offset + length > axis_len:
            raise FormatError(f"{path}: CAindex window [{start + 1}, {stop}] of depth {z + 1} cannot be centred in "
                              f"kernel {name} of length {axis_len}")
    o_t = n_t // 2 - length // 2
    o_s = n_s // 2 - length // 2
    out[..., o_t:o_t + length, o_s:o_s + length] = depth[..., start:stop, start:stop]
    return out


def kernel_bounding_box(depth: np.ndarray) -> tuple[tuple[int, int], tuple[int, int]] | None:
    """Bounding box of the nonzero kernel taps of one depth (n_y, n_x, n_t, n_s).

    Returns ``((row_first, row_last), (col_first, col_last))``, 0-based inclusive, or None when
    the depth is all zero.
    """
    nz = np.asarray(depth) != 0
    rows = np.flatnonzero(nz.any(axis=(0, 1, 3)))
    cols = np.flatnonzero(nz.any(axis=(0, 1, 2)))
    if rows.size == 0:
        return None
    return (int(rows[0]), int(rows[-1])), (int(cols[0]), int(cols[-1]))


def ca_index_from_support(supports: Sequence[tuple | None], n_t: int, n_s: int) -> np.ndarray | None:
    """Prevedel-style ``CAindex`` (n_z × 2, 1-based inclusive) covering each depth's support.

    The window is symmetric about the kernel centre, as MATLAB's 'same' convolution needs. Returns
    None when the kernel is not square (``CAindex`` uses one range for rows and columns).
    """
    if n_t != n_s:
        return None
    c = n_t // 2
    rows = []
    for sup in supports:
        if sup is None:
            half = 0
        else:
            (r0, r1), (c0, c1) = sup
            half = max(c - r0, r1 - c, c - c0, c1 - c, 0)
        half = min(half, c, n_t - 1 - c)
        rows.append((c - half + 1, c + half + 1))
    return np.asarray(rows, dtype=np.float64)
