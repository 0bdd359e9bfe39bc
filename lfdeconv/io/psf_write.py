"""Writing PSF files: :class:`PSFWriter` (depth by depth, atomically), :func:`write_psf`, :func:`write_matlab`.

The formats are described in :mod:`lfdeconv.io.psf_meta`.
"""
from __future__ import annotations

import io
import json
import struct
import time
import zipfile
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from lfdeconv import __version__
from lfdeconv.io.atomic import PathLike, atomic_path, check_output
from lfdeconv.io.psf_memmap import release_pages
from lfdeconv.io.psf_meta import (FORMAT_NAME, FORMAT_VERSION, H5_SWAP, MAT_V5_LIMIT, META_KEY, TO_MATLAB,
                                  ca_index_from_support, check_kind, kernel_bounding_box, psf_axes, psf_format)

__all__ = ["PSFWriter", "matlab_class", "meta_record", "write_matlab", "write_psf"]


def meta_record(kind: str, shape: tuple[int, ...], dtype: np.dtype, depths: tuple[float, ...] | None,
                 metadata: dict | None) -> dict:
    """The JSON format record of a PSF file (format, kind, axes, shape, dtype, depths, version, ``extra``)."""
    return {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "axes": list(psf_axes(kind)),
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
    """MATLAB's class name (``b"single"``, ``b"double"``, …) of a numpy dtype; ``TypeError`` if it has none."""
    names = {"float32": "single", "float64": "double", "int8": "int8", "int16": "int16", "int32": "int32",
             "int64": "int64", "uint8": "uint8", "uint16": "uint16", "uint32": "uint32", "uint64": "uint64"}
    if np.dtype(dtype).name not in names:
        raise TypeError(f"cannot store {dtype} in a MAT-file; use float32 or float64")
    return names[np.dtype(dtype).name].encode("ascii")


class PSFWriter:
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
        check_kind(kind, allow_none=False)
        self.path = Path(path)
        self.shape = tuple(int(s) for s in shape)
        if len(self.shape) != 5:
            raise ValueError(f"a PSF has 5 dimensions {list(psf_axes(kind))}; got shape {self.shape}")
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
        self.meta = meta_record(kind, self.shape, self.dtype, self.depths, metadata)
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
            self._zip.writestr(META_KEY + ".npy", _npy_bytes(np.array(json.dumps(self.meta))))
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
            h5_shape = tuple(self.shape[i] for i in H5_SWAP)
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
            release_pages(self._mm, z)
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

            out = {self.kind: np.asfortranarray(self._buf.transpose(TO_MATLAB))}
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

    def __enter__(self) -> "PSFWriter":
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
    whether it is ``H`` or ``Ht``. See :class:`PSFWriter` for the other parameters.
    """
    if hasattr(psf, "detach"):
        psf = psf.detach().cpu().numpy()
    arr = np.asarray(psf)
    if arr.ndim != 5:
        raise ValueError(f"a PSF has 5 dimensions {list(psf_axes(kind))}; got shape {arr.shape}")
    with PSFWriter(path, arr.shape, arr.dtype, kind, depths_um=depths_um, metadata=metadata,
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
            out = {k: np.asfortranarray(v.transpose(TO_MATLAB)) for k, v in arrays.items()}
            if ca is not None:
                out["CAindex"] = ca
            if depths_um is not None:
                out["depths_um"] = np.asarray(depths_um, dtype=np.float64)[None, :]
            scipy.io.savemat(str(tmp), out, format="5", do_compression=False)
        else:
            import h5py

            with h5py.File(tmp, "w", userblock_size=512, libver="earliest") as h5:
                for k, v in arrays.items():
                    d = h5.create_dataset(k, data=np.ascontiguousarray(v.transpose(H5_SWAP)))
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
