"""PSF files: lfdeconv's npz and TIFF, and Prevedel-style MATLAB files (v5 and v7.3).

In memory a PSF ``H`` or a transposed PSF ``Ht`` is a 5-D array ``(n_z, n_y, n_x, n_t, n_s)``
(depth, class row, class column, kernel row, kernel column; SPEC §1). On disk:

- **npz** (uncompressed, so it can be memory-mapped): the array under the name ``H`` or ``Ht``,
  ``depths_um`` when known, and ``lfdeconv_meta``, a JSON text recording the axes, the shape and
  which of H and Hᵀ the file holds.
- **TIFF**: a tifffile "shaped" TIFF of ``n_z·n_y·n_x`` pages of ``(n_t, n_s)``; the same JSON
  record sits in the ImageDescription. Uncompressed and contiguous, so it can be memory-mapped.
- **MATLAB .mat**: variables ``H``, ``Ht`` (MATLAB order ``(kernel_row, kernel_col, class_row,
  class_col, z)``) and ``CAindex`` (``n_z × 2``, 1-based inclusive kernel crop range per depth,
  the same range for rows and columns) as Prevedel et al.'s code writes them, in v5 (scipy.io) or
  v7.3 (HDF5, where h5py sees every axis reversed). ``CAindex`` is honoured when reading: depth
  ``z`` uses only the kernel window ``CAindex(z,1):CAindex(z,2)``, centred as MATLAB's
  ``conv2(..., 'same')`` centres it.

:func:`open_psf` gives depth-by-depth access (memory-mapped where the format allows) for PSFs
larger than memory; :class:`PsfWriter` writes depth by depth, atomically.
"""
from __future__ import annotations

import io
import json
import mmap as mmap_module
import os
import struct
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from lfdeconv import __version__
from lfdeconv.io.atomic import PathLike, atomic_path, check_output
from lfdeconv.io.errors import FormatError

__all__ = [
    "PSF_AXES", "HT_AXES", "PsfFile", "PsfWriter", "open_psf", "read_psf", "write_psf", "write_matlab",
    "psf_format", "ca_index_from_support", "kernel_bounding_box",
]

PSF_AXES = ("z", "class_y", "class_x", "kernel_y", "kernel_x")  # as lfdeconv.PSF_AXES
HT_AXES = ("z", "pixel_class_y", "pixel_class_x", "kernel_y", "kernel_x")
KINDS = ("H", "Ht")
_META_KEY = "lfdeconv_meta"
_FORMAT_NAME = "lfdeconv-psf"
_FORMAT_VERSION = 1
MAT_V5_LIMIT = 2**31 - 1024  # bytes per variable a v5 MAT-file can hold

# MATLAB order (kernel_row, kernel_col, class_row, class_col, z) <-> ours (SPEC §1).
_FROM_MATLAB = (4, 2, 3, 0, 1)
_TO_MATLAB = (3, 4, 1, 2, 0)
# h5py reverses all axes: (z, class_col, class_row, kernel_col, kernel_row) <-> ours.
_H5_SWAP = (0, 2, 1, 4, 3)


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
    raise FormatError(f"{path}: unknown PSF file type {suffix!r}; use .npz, .tif/.tiff or .mat")


def _axes(kind: str) -> tuple[str, ...]:
    return PSF_AXES if kind == "H" else HT_AXES


def _check_kind(kind: str | None, allow_none: bool = True) -> None:
    if kind is None and allow_none:
        return
    if kind not in KINDS:
        raise ValueError(f"kind must be 'H' or 'Ht'; got {kind!r}")


def _pad_to_5d(shape: tuple[int, ...], path: PathLike, name: str, leading: bool) -> tuple[int, ...]:
    """MATLAB drops trailing singleton dimensions (leading ones as h5py sees them); restore them."""
    if len(shape) > 5 or len(shape) < 2:
        raise FormatError(f"{path}: variable {name} has {len(shape)} dimensions {shape}; a Prevedel-style PSF has 5 "
                          "(kernel_row, kernel_col, class_row, class_col, z)")
    pad = (1,) * (5 - len(shape))
    return pad + tuple(shape) if leading else tuple(shape) + pad


def _parse_ca_index(ca: np.ndarray, n_z: int, n_t: int, n_s: int, path: PathLike) -> tuple[tuple[int, int], ...]:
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


def _honour_ca(depth: np.ndarray, window: tuple[int, int], z: int, path: PathLike) -> np.ndarray:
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


# --------------------------------------------------------------------------------------------
# npz helpers


def _npz_member_memmap(path: PathLike, name: str) -> np.ndarray | None:
    """Memory-map member ``name`` of an uncompressed npz; None if it is compressed."""
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo(name)
        if info.compress_type != zipfile.ZIP_STORED:
            return None
        header_offset = info.header_offset
    with open(path, "rb") as fh:
        fh.seek(header_offset)
        local = fh.read(30)
        if len(local) < 30 or local[:4] != b"PK\x03\x04":
            raise FormatError(f"{path}: corrupt npz (bad local header for {name})")
        name_len, extra_len = struct.unpack("<HH", local[26:30])
        start = header_offset + 30 + name_len + extra_len
        fh.seek(start)
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
        else:
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
        offset = fh.tell()
    if dtype.hasobject:
        raise FormatError(f"{path}: member {name} holds Python objects; save a numeric array")
    need = offset + int(np.prod(shape)) * dtype.itemsize
    if need > os.path.getsize(path):
        raise FormatError(f"{path}: the npz is truncated; write or copy it again")
    return np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=tuple(shape), order="F" if fortran else "C")


def _npz_header(path: PathLike, name: str) -> tuple[tuple[int, ...], np.dtype]:
    with zipfile.ZipFile(path) as zf, zf.open(name) as fh:
        version = np.lib.format.read_magic(fh)
        reader = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, _, dtype = reader(fh)
    return tuple(shape), dtype


def _release_pages(array: Any, z: int) -> None:
    """Drop the pages of ``array[z]`` of a memory map from this process (they stay in the page cache).

    Without this, streaming a large PSF through a memory map keeps every page it touched counted
    in the process's resident memory, although the kernel could reclaim them. Dirty pages must
    be flushed first.
    """
    mm = getattr(array, "_mmap", None)
    if mm is None or not hasattr(mm, "madvise") or not hasattr(mmap_module, "MADV_DONTNEED"):
        return
    try:
        depth_bytes = int(np.prod(array.shape[1:])) * array.dtype.itemsize
        offset = int(getattr(array, "offset", 0))
        begin = offset - (offset - offset % mmap_module.ALLOCATIONGRANULARITY) + z * depth_bytes
        first = begin - begin % mmap_module.PAGESIZE
        end = min(begin + depth_bytes, len(mm))
        if end > first:
            mm.madvise(mmap_module.MADV_DONTNEED, first, end - first)
    except (ValueError, OSError):
        pass


# --------------------------------------------------------------------------------------------
# reading


@dataclass
class PsfFile:
    """An open PSF file: metadata now, data one depth at a time or all at once.

    Use as a context manager (it may hold an HDF5 handle). ``shape`` is always our 5-D layout
    ``(n_z, n_y, n_x, n_t, n_s)``; :meth:`depth` returns one ``(n_y, n_x, n_t, n_s)`` slice with
    any ``CAindex`` crop applied; :meth:`load` reads everything into memory.

    Attributes
    ----------
    path, format : the file and its format (``"npz"``, ``"tiff"``, ``"mat5"``, ``"mat73"``).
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
        return self.shape[0]

    @property
    def nbytes(self) -> int:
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
            d = _honour_ca(d, self.ca_index[z], z, self.path)
        return d

    def _release(self, z: int) -> None:
        _release_pages(self._array, z)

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
        if self._h5 is not None:
            self._h5.close()
            self._h5 = None
        self._array = None

    def __enter__(self) -> "PsfFile":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @property
    def _h5_shape(self) -> tuple[int, ...]:
        return tuple(self.shape[i] for i in _H5_SWAP)


def _validate_meta(meta: dict, shape: tuple[int, ...], path: PathLike) -> str:
    if meta.get("format") not in (None, _FORMAT_NAME):
        raise FormatError(f"{path}: metadata declares format {meta.get('format')!r}, not {_FORMAT_NAME!r}")
    kind = meta.get("kind")
    if kind not in KINDS:
        raise FormatError(f"{path}: metadata 'kind' is {kind!r}; it must say whether the file holds 'H' or 'Ht'")
    axes = meta.get("axes")
    if axes is not None and (len(axes) != len(shape) or tuple(axes) != _axes(kind)):
        raise FormatError(f"{path}: declared axes {list(axes)} disagree with the data's {len(shape)} dimensions "
                          f"{tuple(shape)}; expected axes {list(_axes(kind))}")
    declared = meta.get("shape")
    if declared is not None and tuple(declared) != tuple(shape):
        raise FormatError(f"{path}: declared layout shape {tuple(declared)} disagrees with the stored array's shape "
                          f"{tuple(shape)}; the file was altered or written incorrectly")
    if len(shape) != 5:
        raise FormatError(f"{path}: a PSF must have 5 dimensions {list(_axes(kind))}; the file holds shape {tuple(shape)}")
    return kind


def _depths(meta_depths: Any, n_z: int, path: PathLike) -> tuple[float, ...] | None:
    if meta_depths is None:
        return None
    d = np.asarray(meta_depths, dtype=np.float64).ravel()
    if d.size == 0:
        return None
    if d.size != n_z:
        raise FormatError(f"{path}: {d.size} depths recorded for a PSF with {n_z} depths")
    return tuple(float(v) for v in d)


def _open_npz(path: Path, kind: str | None, mmap: bool) -> PsfFile:
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise FormatError(f"{path}: not a readable npz file ({exc}); it may be truncated") from exc
    with zf:
        names = [n[:-4] for n in zf.namelist() if n.endswith(".npy")]
        meta = {}
        if _META_KEY in names:
            with zf.open(_META_KEY + ".npy") as fh:
                try:
                    meta = json.loads(str(np.lib.format.read_array(fh, allow_pickle=False)))
                except (ValueError, json.JSONDecodeError) as exc:
                    raise FormatError(f"{path}: unreadable {_META_KEY} entry ({exc})") from exc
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
        shape, dtype = _npz_header(path, name + ".npy")
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        raise FormatError(f"{path}: array {name} is unreadable ({exc}); the file may be truncated") from exc
    meta = {"kind": name, **meta} if "kind" not in meta else meta
    kind = _validate_meta(meta, shape, path)
    arr = _npz_member_memmap(path, name + ".npy") if mmap else None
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
    return PsfFile(path=path, format="npz", kind=kind, shape=tuple(shape), dtype=np.dtype(dtype),
                   depths_um=_depths(depths, shape[0], path), metadata=meta, memory_mapped=mapped,
                   variables=tuple(names), _array=arr)


def _open_tiff(path: Path, kind: str | None, mmap: bool) -> PsfFile:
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
    kind = _validate_meta(meta, shape, path)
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
    return PsfFile(path=path, format="tiff", kind=kind, shape=shape, dtype=dtype,
                   depths_um=_depths(meta.get("depths_um"), shape[0], path), metadata=meta,
                   memory_mapped=mapped, _array=arr)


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


def _open_mat5(path: Path, kind: str | None) -> PsfFile:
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
    raw = raw.reshape(_pad_to_5d(raw.shape, path, name, leading=False), order="F")
    arr = np.ascontiguousarray(raw.transpose(_FROM_MATLAB))
    shape = tuple(arr.shape)
    ca = _parse_ca_index(mat["CAindex"], shape[0], shape[3], shape[4], path) if "CAindex" in mat else None
    return PsfFile(path=path, format="mat5", kind=name, shape=shape, dtype=arr.dtype,
                   depths_um=_depths(mat.get("depths_um"), shape[0], path), ca_index=ca,
                   variables=tuple(names), _array=arr)


def _open_mat73(path: Path, kind: str | None) -> PsfFile:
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
        h5_shape = _pad_to_5d(tuple(ds.shape), path, name, leading=True)
        shape = tuple(h5_shape[i] for i in _H5_SWAP)
        ca = None
        if "CAindex" in h5:
            ca_raw = np.asarray(h5["CAindex"][()]).T  # back to MATLAB order
            ca = _parse_ca_index(ca_raw, shape[0], shape[3], shape[4], path)
        depths = np.asarray(h5["depths_um"][()]).T if "depths_um" in h5 else None
        psf = PsfFile(path=path, format="mat73", kind=name, shape=shape, dtype=np.dtype(ds.dtype),
                      depths_um=_depths(depths, shape[0], path), ca_index=ca, variables=tuple(names),
                      memory_mapped=True, _array=ds, _h5=h5)
        return psf
    except Exception:
        h5.close()
        raise


def open_psf(path: PathLike, kind: str | None = None, mmap: bool = True) -> PsfFile:
    """Open a PSF file for reading (see the module docstring for the formats).

    Parameters
    ----------
    path : a ``.npz``, ``.tif``/``.tiff`` or ``.mat`` file.
    kind : ``"H"`` or ``"Ht"`` to demand one; None takes what the file declares (a .mat holding
        both gives ``H``).
    mmap : memory-map the data where the format allows (uncompressed npz, contiguous TIFF; v7.3
        files are always read lazily through HDF5).

    Returns
    -------
    PsfFile, to be closed (use ``with``).
    """
    _check_kind(kind)
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    fmt = psf_format(path)
    if fmt == "npz":
        return _open_npz(path, kind, mmap)
    if fmt == "tiff":
        return _open_tiff(path, kind, mmap)
    if fmt == "mat5":
        return _open_mat5(path, kind)
    return _open_mat73(path, kind)


def read_psf(path: PathLike, kind: str | None = None) -> tuple[np.ndarray, PsfFile]:
    """Read a whole PSF into memory: ``(array (n_z, n_y, n_x, n_t, n_s), PsfFile)``."""
    with open_psf(path, kind=kind, mmap=False) as psf:
        return psf.load(), psf


# --------------------------------------------------------------------------------------------
# writing


def _meta_record(kind: str, shape: tuple[int, ...], dtype: np.dtype, depths: tuple[float, ...] | None,
                 metadata: dict | None) -> dict:
    return {
        "format": _FORMAT_NAME,
        "format_version": _FORMAT_VERSION,
        "kind": kind,
        "axes": list(_axes(kind)),
        "shape": [int(s) for s in shape],
        "dtype": np.dtype(dtype).name,
        "depths_um": list(depths) if depths is not None else None,
        "lfdeconv_version": __version__,
        "extra": dict(metadata or {}),
    }


def _npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def _mat73_userblock() -> bytes:
    text = (f"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: {time.strftime('%a %b %d %H:%M:%S %Y')} "
            "HDF5 schema 1.00 .")
    head = text.encode("ascii").ljust(116, b" ")[:116]
    return head + b"\x00" * 8 + struct.pack("<H", 0x0200) + b"IM"


def matlab_class(dtype: np.dtype) -> bytes:
    names = {"float32": "single", "float64": "double", "int8": "int8", "int16": "int16", "int32": "int32",
             "int64": "int64", "uint8": "uint8", "uint16": "uint16", "uint32": "uint32", "uint64": "uint64"}
    if np.dtype(dtype).name not in names:
        raise TypeError(f"cannot store {dtype} in a MAT-file; use float32 or float64")
    return names[np.dtype(dtype).name].encode("ascii")


class PsfWriter:
    """Write a PSF depth by depth, atomically (the file appears only when every depth is written).

    Parameters
    ----------
    path : output ``.npz``, ``.tif``/``.tiff`` or ``.mat``.
    shape : 5-D shape in our layout; dtype : sample type.
    kind : ``"H"`` or ``"Ht"``.
    depths_um : optional depth per plane (micrometres).
    metadata : extra JSON-serialisable provenance (stored in npz/TIFF metadata).
    overwrite : replace an existing file. inputs : paths that must not be written.
    mat_version : ``"5"``, ``"7.3"`` or ``"auto"`` (v5 while the array fits its 2 GiB limit).
    ca_index : for .mat, a MATLAB ``CAindex`` to store, ``"auto"`` (from the written data's
        support, square kernels only) or None.

    Depths must be written in order with :meth:`write_depth`; use as a context manager. MAT v5
    files are assembled in memory (scipy cannot stream them): use npz, TIFF or v7.3 for PSFs larger
    than memory.
    """

    def __init__(self, path: PathLike, shape: Sequence[int], dtype: Any, kind: str, *,
                 depths_um: Sequence[float] | None = None, metadata: dict | None = None,
                 overwrite: bool = False, inputs: Iterable[PathLike] = (), mat_version: str = "auto",
                 ca_index: Any = "auto") -> None:
        _check_kind(kind, allow_none=False)
        self.path = Path(path)
        self.shape = tuple(int(s) for s in shape)
        if len(self.shape) != 5:
            raise ValueError(f"a PSF has 5 dimensions {list(_axes(kind))}; got shape {self.shape}")
        self.dtype = np.dtype(dtype)
        self.kind = kind
        self.depths = None if depths_um is None else tuple(float(d) for d in depths_um)
        if self.depths is not None and len(self.depths) != self.shape[0]:
            raise ValueError(f"{len(self.depths)} depths given for {self.shape[0]} PSF depths")
        self.format = psf_format(self.path)
        if self.format.startswith("mat"):
            if mat_version not in ("auto", "5", "7.3"):
                raise ValueError(f"mat_version must be '5', '7.3' or 'auto'; got {mat_version!r}")
            nbytes = int(np.prod(self.shape)) * self.dtype.itemsize
            if mat_version == "auto":
                mat_version = "5" if nbytes < MAT_V5_LIMIT else "7.3"
            elif mat_version == "5" and nbytes >= MAT_V5_LIMIT:
                raise ValueError(f"{self.path}: {nbytes / 2**30:.1f} GiB does not fit a v5 MAT-file (2 GiB per "
                                 "variable); use mat_version '7.3'")
            self.format = "mat5" if mat_version == "5" else "mat73"
            matlab_class(self.dtype)
        self.meta = _meta_record(kind, self.shape, self.dtype, self.depths, metadata)
        self._ca = ca_index
        self._supports: list = []
        self._next = 0
        check_output(self.path, overwrite, inputs)
        self._ctx = atomic_path(self.path, overwrite, inputs)
        self._tmp = self._ctx.__enter__()
        try:
            self._open()
        except BaseException as exc:
            self._abort()
            try:
                self._ctx.__exit__(type(exc), exc, exc.__traceback__)
            except BaseException:
                pass
            raise

    # format-specific -----------------------------------------------------------------------
    def _open(self) -> None:
        if self.format == "npz":
            self._zip = zipfile.ZipFile(self._tmp, "w", compression=zipfile.ZIP_STORED, allowZip64=True)
            self._zip.writestr(_META_KEY + ".npy", _npy_bytes(np.array(json.dumps(self.meta))))
            if self.depths is not None:
                self._zip.writestr("depths_um.npy", _npy_bytes(np.asarray(self.depths, dtype=np.float64)))
            self._member = self._zip.open(self.kind + ".npy", "w", force_zip64=True)
            header = {"descr": np.lib.format.dtype_to_descr(self.dtype), "fortran_order": False, "shape": self.shape}
            np.lib.format.write_array_header_2_0(self._member, header)
        elif self.format == "tiff":
            import tifffile

            self._mm = tifffile.memmap(self._tmp, shape=self.shape, dtype=self.dtype, photometric="minisblack",
                                       metadata={"lfdeconv": self.meta})
        elif self.format == "mat73":
            import h5py

            self._h5 = h5py.File(self._tmp, "w", userblock_size=512, libver="earliest")
            h5_shape = tuple(self.shape[i] for i in _H5_SWAP)
            chunks = (1,) + h5_shape[1:] if int(np.prod(h5_shape[1:])) * self.dtype.itemsize < 2**31 else True
            self._ds = self._h5.create_dataset(self.kind, shape=h5_shape, dtype=self.dtype, chunks=chunks)
            self._ds.attrs["MATLAB_class"] = np.bytes_(matlab_class(self.dtype))
        else:  # mat5: assembled in memory
            self._buf = np.empty(self.shape, dtype=self.dtype)

    def write_depth(self, z: int, array: Any) -> None:
        """Write depth ``z`` (shape ``(n_y, n_x, n_t, n_s)``); depths go in order 0, 1, ..."""
        if z != self._next:
            raise ValueError(f"depths must be written in order; expected depth {self._next}, got {z}")
        if hasattr(array, "detach"):
            array = array.detach().cpu().numpy()
        a = np.asarray(array)
        if a.shape != self.shape[1:]:
            raise ValueError(f"depth {z} has shape {a.shape}; expected {self.shape[1:]}")
        a = np.ascontiguousarray(a, dtype=self.dtype)
        if self.format.startswith("mat") and isinstance(self._ca, str) and self._ca == "auto":
            self._supports.append(kernel_bounding_box(a))
        if self.format == "npz":
            self._member.write(memoryview(a).cast("B"))
        elif self.format == "tiff":
            self._mm[z] = a
            self._mm.flush()
            _release_pages(self._mm, z)
        elif self.format == "mat73":
            self._ds[z] = a.transpose(1, 0, 3, 2)
        else:
            self._buf[z] = a
        self._next += 1

    def _ca_array(self) -> np.ndarray | None:
        if isinstance(self._ca, str) and self._ca == "auto":
            return ca_index_from_support(self._supports, self.shape[3], self.shape[4])
        return None if self._ca is None else np.asarray(self._ca, dtype=np.float64)

    def _finish(self) -> None:
        if self._next != self.shape[0]:
            raise ValueError(f"{self.path}: only {self._next} of {self.shape[0]} depths were written")
        if self.format == "npz":
            self._member.close()
            self._zip.close()
        elif self.format == "tiff":
            self._mm.flush()
            del self._mm
        elif self.format == "mat73":
            ca = self._ca_array()
            if ca is not None:
                d = self._h5.create_dataset("CAindex", data=ca.T)
                d.attrs["MATLAB_class"] = np.bytes_(b"double")
            if self.depths is not None:
                d = self._h5.create_dataset("depths_um", data=np.asarray(self.depths, dtype=np.float64)[:, None])
                d.attrs["MATLAB_class"] = np.bytes_(b"double")
            self._h5.close()
            with open(self._tmp, "r+b") as fh:
                fh.write(_mat73_userblock())
        else:
            import scipy.io

            out = {self.kind: np.asfortranarray(self._buf.transpose(_TO_MATLAB))}
            ca = self._ca_array()
            if ca is not None:
                out["CAindex"] = ca
            if self.depths is not None:
                out["depths_um"] = np.asarray(self.depths, dtype=np.float64)[None, :]
            del self._buf
            scipy.io.savemat(str(self._tmp), out, format="5", do_compression=False, oned_as="row")

    def _abort(self) -> None:
        for attr in ("_member", "_zip", "_h5"):
            obj = getattr(self, attr, None)
            if obj is not None:
                try:
                    obj.close()
                except Exception:
                    pass
        self._mm = None
        self._buf = None

    def close(self) -> Path:
        """Finish the file and move it into place; returns the path."""
        try:
            self._finish()
        except BaseException as exc:
            self._abort()
            self._ctx.__exit__(type(exc), exc, exc.__traceback__)
            raise
        self._ctx.__exit__(None, None, None)
        return self.path

    def __enter__(self) -> "PsfWriter":
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self._abort()
            try:
                self._ctx.__exit__(exc_type, exc, tb)
            except BaseException:
                pass


def write_psf(path: PathLike, psf: Any, kind: str = "H", *, depths_um: Sequence[float] | None = None,
              metadata: dict | None = None, overwrite: bool = False, mat_version: str = "auto",
              ca_index: Any = "auto") -> Path:
    """Write a 5-D PSF array or tensor ``(n_z, n_y, n_x, n_t, n_s)`` to ``path``; atomic.

    The format follows the extension (``.npz``, ``.tif``/``.tiff``, ``.mat``); ``kind`` records
    whether it is ``H`` or ``Ht``. See :class:`PsfWriter` for the other parameters.
    """
    if hasattr(psf, "detach"):
        psf = psf.detach().cpu().numpy()
    arr = np.asarray(psf)
    if arr.ndim != 5:
        raise ValueError(f"a PSF has 5 dimensions {list(_axes(kind))}; got shape {arr.shape}")
    with PsfWriter(path, arr.shape, arr.dtype, kind, depths_um=depths_um, metadata=metadata,
                   overwrite=overwrite, mat_version=mat_version, ca_index=ca_index) as w:
        for z in range(arr.shape[0]):
            w.write_depth(z, arr[z])
    return Path(path)


def write_matlab(path: PathLike, *, H: Any = None, Ht: Any = None, ca_index: Any = "auto",
                 depths_um: Sequence[float] | None = None, version: str = "auto",
                 overwrite: bool = False) -> Path:
    """Write a Prevedel-style MAT-file holding ``H`` and/or ``Ht`` and ``CAindex``; atomic.

    Arrays are in our layout ``(n_z, n_y, n_x, n_t, n_s)`` and are stored in MATLAB's order
    ``(kernel_row, kernel_col, class_row, class_col, z)``. ``ca_index`` is a MATLAB ``CAindex``
    (n_z × 2, 1-based inclusive), ``"auto"`` (from the support of H, or of Ht) or None.
    ``version`` is ``"5"``, ``"7.3"`` or ``"auto"``.
    """
    import scipy.io

    arrays = {}
    for name, a in (("H", H), ("Ht", Ht)):
        if a is not None:
            if hasattr(a, "detach"):
                a = a.detach().cpu().numpy()
            a = np.asarray(a)
            if a.ndim != 5:
                raise ValueError(f"{name} must have 5 dimensions; got shape {a.shape}")
            matlab_class(a.dtype)
            arrays[name] = a
    if not arrays:
        raise ValueError("give H, Ht or both")
    if Path(path).suffix.lower() != ".mat":
        raise ValueError(f"{path}: a MAT-file name must end in .mat")
    first = next(iter(arrays.values()))
    if isinstance(ca_index, str) and ca_index == "auto":
        ca = ca_index_from_support([kernel_bounding_box(first[z]) for z in range(first.shape[0])], *first.shape[3:])
    else:
        ca = None if ca_index is None else np.asarray(ca_index, dtype=np.float64)
    total = max(a.nbytes for a in arrays.values())
    if version == "auto":
        version = "5" if total < MAT_V5_LIMIT else "7.3"
    if version not in ("5", "7.3"):
        raise ValueError(f"version must be '5', '7.3' or 'auto'; got {version!r}")
    with atomic_path(path, overwrite) as tmp:
        if version == "5":
            out = {k: np.asfortranarray(v.transpose(_TO_MATLAB)) for k, v in arrays.items()}
            if ca is not None:
                out["CAindex"] = ca
            if depths_um is not None:
                out["depths_um"] = np.asarray(depths_um, dtype=np.float64)[None, :]
            scipy.io.savemat(str(tmp), out, format="5", do_compression=False)
        else:
            import h5py

            with h5py.File(tmp, "w", userblock_size=512, libver="earliest") as h5:
                for k, v in arrays.items():
                    d = h5.create_dataset(k, data=np.ascontiguousarray(v.transpose(_H5_SWAP)))
                    d.attrs["MATLAB_class"] = np.bytes_(matlab_class(v.dtype))
                if ca is not None:
                    d = h5.create_dataset("CAindex", data=ca.T)
                    d.attrs["MATLAB_class"] = np.bytes_(b"double")
                if depths_um is not None:
                    d = h5.create_dataset("depths_um", data=np.asarray(depths_um, dtype=np.float64)[:, None])
                    d.attrs["MATLAB_class"] = np.bytes_(b"double")
            with open(tmp, "r+b") as fh:
                fh.write(_mat73_userblock())
    return Path(path)
