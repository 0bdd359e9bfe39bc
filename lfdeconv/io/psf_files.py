"""Reading PSF files: :func:`open_psf` (depth by depth, memory-mapped where the format allows) and :func:`read_psf`.

The formats (npz, TIFF, MATLAB v5 and v7.3) are described in :mod:`lfdeconv.io.psf_meta`; writing
is :mod:`lfdeconv.io.psf_write` (its names are re-exported here for the callers of the former
single module).
"""
from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from lfdeconv.core.resources import check_memory
from lfdeconv.io.atomic import PathLike
from lfdeconv.io.errors import FormatError
from lfdeconv.io.psf_memmap import npz_header, npz_member_memmap, release_pages
from lfdeconv.io.psf_meta import (FORMAT_NAME, FROM_MATLAB, H5_SWAP, KINDS, META_KEY, check_kind, honour_ca, pad_to_5d,
                                  parse_ca_index, psf_axes, psf_read_format)

__all__ = ["PSFFile", "open_psf", "read_psf", "validate_meta", "recorded_depths", "check_whole_read", "open_mat5"]


@dataclass
class PSFFile:
    """An open PSF file: metadata now, data one depth at a time or all at once.

    Use as a context manager (it may hold an HDF5 handle). ``shape`` is always our 5-D layout
    ``(n_z, n_y, n_x, n_t, n_s)``; :meth:`depth` returns one ``(n_y, n_x, n_t, n_s)`` slice with
    any ``CAindex`` crop applied; :meth:`load` reads everything into memory.

    Attributes
    ----------
    path, format : the file and its format (``"npz"``, ``"npy"``, ``"tiff"``, ``"mat5"``, ``"mat73"``).
    kind : ``"H"`` or ``"Ht"``.
    shape, dtype : of the 5-D array in our layout.
    depths_um : depth of each plane in micrometres, when the file records it.
    ca_index : per-depth 0-based half-open kernel window from a MATLAB ``CAindex``, else None.
    metadata : the file's lfdeconv metadata (empty for foreign files).
    memory_mapped : whether :meth:`depth` reads from a memory map (no full load).
    variables : for .mat files, the variables the file holds.
    """

    path: Path
    format: str
    kind: str
    shape: tuple[int, int, int, int, int]
    dtype: np.dtype
    depths_um: tuple[float, ...] | None = None
    ca_index: tuple[tuple[int, int], ...] | None = None
    metadata: dict = field(default_factory=dict)
    memory_mapped: bool = False
    variables: tuple[str, ...] = ()
    _array: Any = None  # ndarray / memmap in our layout, or an h5py dataset (h5 order)
    _h5: Any = None

    @property
    def n_z(self) -> int:
        """Number of depths, ``shape[0]``."""
        return self.shape[0]

    @property
    def nbytes(self) -> int:
        """Bytes of the whole array in memory."""
        return int(np.prod(self.shape)) * self.dtype.itemsize

    def depth(self, z: int) -> np.ndarray:
        """Depth ``z`` as an in-memory array (n_y, n_x, n_t, n_s), CAindex honoured."""
        if not 0 <= z < self.n_z:
            raise IndexError(f"depth {z} out of range for {self.n_z} depths")
        if self._h5 is not None:
            raw = np.asarray(self._array[z]) if self._array.ndim == 5 else np.asarray(self._array[()]).reshape(
                self._h5_shape)[z]
            d = np.ascontiguousarray(raw.transpose(1, 0, 3, 2))
        else:
            d = np.array(self._array[z])  # a writable in-memory copy, also of a memory map
            self._release(z)
        if self.ca_index is not None:
            d = honour_ca(d, self.ca_index[z], z, self.path)
        return d

    def _release(self, z: int) -> None:
        release_pages(self._array, z)

    def load(self) -> np.ndarray:
        """The whole 5-D array in memory (a copy; the file is never modified)."""
        if self._h5 is None and self.ca_index is None:
            return np.array(self._array)
        out = np.empty(self.shape, dtype=self.dtype)
        for z in range(self.n_z):
            out[z] = self.depth(z)
        return out

    def array(self) -> np.ndarray:
        """The 5-D array in our layout: a read-only memory map where possible, else :meth:`load`.

        A v7.3 file is read lazily through HDF5 in its own (reversed) axis order, so it is loaded.
        """
        if self.memory_mapped and self.ca_index is None and self._h5 is None:
            return self._array
        return self.load()

    def close(self) -> None:
        """Close the file (an HDF5 handle, a memory map); the metadata stay readable."""
        if self._h5 is not None:
            self._h5.close()
            self._h5 = None
        self._array = None

    def __enter__(self) -> "PSFFile":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @property
    def _h5_shape(self) -> tuple[int, ...]:
        return tuple(self.shape[i] for i in H5_SWAP)


def validate_meta(meta: dict, shape: tuple[int, ...], path: PathLike) -> str:
    """Check a file's format record against its array's ``shape``; return its kind (``"H"`` or ``"Ht"``)."""
    if meta.get("format") not in (None, FORMAT_NAME):
        raise FormatError(f"{path}: metadata declares format {meta.get('format')!r}, not {FORMAT_NAME!r}")
    kind = meta.get("kind")
    if kind not in KINDS:
        raise FormatError(f"{path}: metadata 'kind' is {kind!r}; it must say whether the file holds 'H' or 'Ht'")
    axes = meta.get("axes")
    if axes is not None and (len(axes) != len(shape) or tuple(axes) != psf_axes(kind)):
        raise FormatError(f"{path}: declared axes {list(axes)} disagree with the data's {len(shape)} dimensions "
                          f"{tuple(shape)}; expected axes {list(psf_axes(kind))}")
    declared = meta.get("shape")
    if declared is not None and tuple(declared) != tuple(shape):
        raise FormatError(f"{path}: declared layout shape {tuple(declared)} disagrees with the stored array's shape "
                          f"{tuple(shape)}; the file was altered or written incorrectly")
    if len(shape) != 5:
        raise FormatError(f"{path}: a PSF must have 5 dimensions {list(psf_axes(kind))}; the file holds shape {tuple(shape)}")
    return kind


def recorded_depths(meta_depths: Any, n_z: int, path: PathLike) -> tuple[float, ...] | None:
    """The recorded depths (µm) as ``n_z`` floats, or None when none are recorded."""
    if meta_depths is None:
        return None
    d = np.asarray(meta_depths, dtype=np.float64).ravel()
    if d.size == 0:
        return None
    if d.size != n_z:
        raise FormatError(f"{path}: {d.size} depths recorded for a PSF with {n_z} depths")
    return tuple(float(v) for v in d)


def _open_npz(path: Path, kind: str | None, mmap: bool) -> PSFFile:
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise FormatError(f"{path}: not a readable npz file ({exc}); it may be truncated") from exc
    with zf:
        names = [n[:-4] for n in zf.namelist() if n.endswith(".npy")]
        meta = {}
        if META_KEY in names:
            with zf.open(META_KEY + ".npy") as fh:
                try:
                    meta = json.loads(str(np.lib.format.read_array(fh, allow_pickle=False)))
                except (ValueError, json.JSONDecodeError) as exc:
                    raise FormatError(f"{path}: unreadable {META_KEY} entry ({exc})") from exc
    present = [k for k in KINDS if k in names]
    if meta.get("kind") in KINDS:
        name = meta["kind"]
        if name not in names:
            raise FormatError(f"{path}: metadata says the file holds {name} but there is no array {name!r} "
                              f"(found {names})")
    elif kind is not None:
        if kind not in names:
            raise FormatError(f"{path}: no array named {kind!r} (found {names}); save with np.savez(path, {kind}=array)")
        name = kind
    elif present:
        name = present[0]
    else:
        raise FormatError(f"{path}: no array named 'H' or 'Ht' (found {names}); save with np.savez(path, H=H)")
    if kind is not None and name != kind:
        raise FormatError(f"{path}: the file holds {name}, not {kind}")
    try:
        shape, dtype = npz_header(path, name + ".npy")
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        raise FormatError(f"{path}: array {name} is unreadable ({exc}); the file may be truncated") from exc
    meta = {"kind": name, **meta} if "kind" not in meta else meta
    kind = validate_meta(meta, shape, path)
    arr = npz_member_memmap(path, name + ".npy") if mmap else None
    mapped = arr is not None
    if arr is None:
        try:
            with np.load(path, allow_pickle=False) as npz:
                arr = npz[name]
        except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
            raise FormatError(f"{path}: array {name} is unreadable ({exc}); the file may be truncated") from exc
    depths = meta.get("depths_um")
    if depths is None and "depths_um" in names:
        with np.load(path, allow_pickle=False) as npz:
            depths = npz["depths_um"]
    return PSFFile(path=path, format="npz", kind=kind, shape=tuple(shape), dtype=np.dtype(dtype),
                   depths_um=recorded_depths(depths, shape[0], path), metadata=meta, memory_mapped=mapped,
                   variables=tuple(names), _array=arr)


def _open_tiff(path: Path, kind: str | None, mmap: bool) -> PSFFile:
    import tifffile

    from lfdeconv.io.tiff import open_tiff

    with open_tiff(path) as tif:
        series = tif.series[0]
        shape = tuple(series.shape)
        dtype = np.dtype(series.dtype)
        meta = {}
        shaped = tif.shaped_metadata
        if shaped and isinstance(shaped[0], dict) and isinstance(shaped[0].get("lfdeconv"), dict):
            meta = dict(shaped[0]["lfdeconv"])
        contiguous = getattr(series, "dataoffset", None) is not None
    if not meta:
        if kind is None:
            raise FormatError(f"{path}: this TIFF does not record a PSF layout (no lfdeconv metadata), so it is unknown "
                              "whether it holds H or Ht; write it with lfdeconv.io.write_psf (or read it in Python with "
                              "open_psf(path, kind='H'))")
        meta = {"kind": kind}
    elif kind is not None and meta.get("kind") != kind:
        raise FormatError(f"{path}: the file holds {meta.get('kind')}, not {kind}")
    kind = validate_meta(meta, shape, path)
    arr = None
    if mmap and contiguous:
        try:
            arr = tifffile.memmap(path, mode="r")
        except ValueError:
            arr = None
    mapped = arr is not None
    if arr is None:
        with open_tiff(path) as tif:
            arr = tif.series[0].asarray()
    if tuple(arr.shape) != shape:
        arr = arr.reshape(shape)
    return PSFFile(path=path, format="tiff", kind=kind, shape=shape, dtype=dtype,
                   depths_um=recorded_depths(meta.get("depths_um"), shape[0], path), metadata=meta,
                   memory_mapped=mapped, _array=arr)


def _open_npy(path: Path, kind: str | None, mmap: bool) -> PSFFile:
    """A bare ``.npy`` array ``(n_z, n_y, n_x, n_t, n_s)``: ``H`` unless ``kind`` says ``Ht``; no depths, no voxel size."""
    try:
        arr = np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise FormatError(f"{path}: not a readable .npy array ({exc}); it may be truncated") from exc
    if not isinstance(arr, np.ndarray) or not np.issubdtype(arr.dtype, np.number):
        raise FormatError(f"{path}: the .npy file holds {getattr(arr, 'dtype', type(arr).__name__)}; "
                          "expected a numeric PSF array")
    kind = kind or "H"
    validate_meta({"kind": kind}, tuple(arr.shape), path)
    return PSFFile(path=path, format="npy", kind=kind, shape=tuple(arr.shape), dtype=np.dtype(arr.dtype),
                   memory_mapped=isinstance(arr, np.memmap), _array=arr)


def _choose_mat_variable(names: Iterable[str], kind: str | None, path: Path) -> str:
    names = list(names)
    if kind is not None:
        if kind not in names:
            raise FormatError(f"{path}: the MAT-file has no variable {kind!r} (variables: {names})")
        return kind
    for k in KINDS:
        if k in names:
            return k
    raise FormatError(f"{path}: the MAT-file has no variable 'H' (nor 'Ht'); variables found: {names}. "
                      "A Prevedel-style PSF file holds H (and usually Ht and CAindex).")


def open_mat5(path: Path, kind: str | None) -> PSFFile:
    """Open a MATLAB v5 PSF file, which scipy reads whole (see :func:`check_whole_read`)."""
    import scipy.io

    try:
        whos = scipy.io.whosmat(path)
    except Exception as exc:
        raise FormatError(f"{path}: not a readable MATLAB file ({exc})") from exc
    names = [w[0] for w in whos]
    name = _choose_mat_variable(names, kind, path)
    wanted = [n for n in (name, "CAindex", "depths_um") if n in names]
    try:
        mat = scipy.io.loadmat(path, variable_names=wanted, squeeze_me=False)
    except Exception as exc:
        raise FormatError(f"{path}: could not read {wanted} ({exc}); the file may be truncated") from exc
    raw = mat[name]
    if not np.issubdtype(raw.dtype, np.number):
        raise FormatError(f"{path}: variable {name} is of MATLAB type {raw.dtype}; expected a numeric array")
    raw = raw.reshape(pad_to_5d(raw.shape, path, name, leading=False), order="F")
    arr = np.ascontiguousarray(raw.transpose(FROM_MATLAB))
    shape = tuple(arr.shape)
    ca = parse_ca_index(mat["CAindex"], shape[0], shape[3], shape[4], path) if "CAindex" in mat else None
    return PSFFile(path=path, format="mat5", kind=name, shape=shape, dtype=arr.dtype,
                   depths_um=recorded_depths(mat.get("depths_um"), shape[0], path), ca_index=ca,
                   variables=tuple(names), _array=arr)


def _open_mat73(path: Path, kind: str | None) -> PSFFile:
    import h5py

    try:
        h5 = h5py.File(path, "r")
    except OSError as exc:
        raise FormatError(f"{path}: not a readable MATLAB v7.3 (HDF5) file ({exc}); it may be truncated") from exc
    try:
        names = [k for k in h5.keys() if not k.startswith("#")]
        name = _choose_mat_variable(names, kind, path)
        ds = h5[name]
        if not isinstance(ds, h5py.Dataset) or not np.issubdtype(ds.dtype, np.number):
            raise FormatError(f"{path}: variable {name} is not a numeric array")
        h5_shape = pad_to_5d(tuple(ds.shape), path, name, leading=True)
        shape = tuple(h5_shape[i] for i in H5_SWAP)
        ca = None
        if "CAindex" in h5:
            ca_raw = np.asarray(h5["CAindex"][()]).T  # back to MATLAB order
            ca = parse_ca_index(ca_raw, shape[0], shape[3], shape[4], path)
        depths = np.asarray(h5["depths_um"][()]).T if "depths_um" in h5 else None
        psf = PSFFile(path=path, format="mat73", kind=name, shape=shape, dtype=np.dtype(ds.dtype),
                      depths_um=recorded_depths(depths, shape[0], path), ca_index=ca, variables=tuple(names),
                      memory_mapped=True, _array=ds, _h5=h5)
        return psf
    except Exception:
        h5.close()
        raise


def open_psf(path: PathLike, kind: str | None = None, mmap: bool = True) -> PSFFile:
    """Open a PSF file for reading (see the module docstring for the formats).

    Parameters
    ----------
    path : a ``.npz``, ``.npy``, ``.tif``/``.tiff`` or ``.mat`` file.
    kind : ``"H"`` or ``"Ht"`` to demand one; None takes what the file declares (a .mat holding
        both gives ``H``; a bare ``.npy``, which declares nothing, is taken as ``H``).
    mmap : memory-map the data where the format allows (uncompressed npz, contiguous TIFF; v7.3
        files are always read lazily through HDF5).

    Returns
    -------
    PSFFile, to be closed (use ``with``).
    """
    check_kind(kind)
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    fmt = psf_read_format(path)
    if fmt == "npz":
        return _open_npz(path, kind, mmap)
    if fmt == "npy":
        return _open_npy(path, kind, mmap)
    if fmt == "tiff":
        return _open_tiff(path, kind, mmap)
    if fmt == "mat5":
        return open_mat5(path, kind)
    return _open_mat73(path, kind)


def read_psf(path: PathLike, kind: str | None = None) -> tuple[np.ndarray, PSFFile]:
    """Read a whole PSF into memory: ``(array (n_z, n_y, n_x, n_t, n_s), PSFFile)``."""
    with open_psf(path, kind=kind, mmap=False) as psf:
        return psf.load(), psf


def check_whole_read(path: str | Path, what: str) -> None:
    """Refuse a PSF file that is read whole when opened (MATLAB v5) if it cannot fit in memory."""
    import torch

    if psf_read_format(path) == "mat5":  # scipy cannot read part of a v5 MAT-file
        check_memory(Path(path).stat().st_size, f"{what}{path} (a MATLAB v5 file, read whole when opened)",
                      torch.device("cpu"), "save it as MATLAB v7.3, npz or TIFF, which are read depth by depth")
