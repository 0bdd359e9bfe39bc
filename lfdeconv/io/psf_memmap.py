"""Memory-mapped npz members and the release of a memory map's pages (for PSFs larger than memory)."""
from __future__ import annotations

import mmap as mmap_module
import os
import struct
import zipfile
from typing import Any

import numpy as np

from lfdeconv.io.atomic import PathLike
from lfdeconv.io.errors import FormatError

__all__ = ["npz_member_memmap", "npz_header", "release_pages"]


def npz_member_memmap(path: PathLike, name: str) -> np.ndarray | None:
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


def npz_header(path: PathLike, name: str) -> tuple[tuple[int, ...], np.dtype]:
    """``(shape, dtype)`` of member ``name`` of an npz, read from its header alone."""
    with zipfile.ZipFile(path) as zf, zf.open(name) as fh:
        version = np.lib.format.read_magic(fh)
        reader = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, _, dtype = reader(fh)
    return tuple(shape), dtype


def release_pages(array: Any, z: int) -> None:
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
