"""Atomic, non-clobbering writes.

Every file lfdeconv writes goes to a temporary file in the destination folder first and is moved
into place with :func:`os.replace` only once it is complete, so a crash never leaves a half-written
output under the final name. Existing outputs are refused unless ``overwrite=True``, and an output
may never be one of the run's inputs.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterable, Iterator

from .errors import OutputExistsError

PathLike = str | os.PathLike


def check_output(path: PathLike, overwrite: bool = False, inputs: Iterable[PathLike] = ()) -> Path:
    """Check that ``path`` may be written; return it as a :class:`Path`.

    Raises :class:`OutputExistsError` if it exists and ``overwrite`` is false, and
    :class:`ValueError` if it is one of ``inputs`` (inputs are never modified) or a folder.
    """
    path = Path(path)
    for inp in inputs:
        try:
            same = Path(inp).resolve() == path.resolve()
        except OSError:
            same = False
        if same:
            raise ValueError(f"output {path} is also an input; choose another output path (inputs are never modified)")
    if path.is_dir():
        raise ValueError(f"output {path} is a folder; give a file name")
    if path.exists() and not overwrite:
        raise OutputExistsError(f"output {path} already exists; pass --overwrite (overwrite=True) to replace it")
    return path


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: PathLike, overwrite: bool = False, inputs: Iterable[PathLike] = ()) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; move it onto ``path`` when the block succeeds.

    The temporary file is removed if the block raises. The existence check runs both before the
    block and again just before the move, so an output that appeared meanwhile is not clobbered.
    """
    path = check_output(path, overwrite, inputs)
    folder = path.parent if str(path.parent) else Path(".")
    folder.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part" + path.suffix, dir=folder)
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, 0o666 & ~_umask())
    try:
        yield tmp_path
        if path.exists() and not overwrite:
            raise OutputExistsError(f"output {path} appeared while it was being written; nothing was replaced")
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_bytes(path: PathLike, data: bytes, overwrite: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    with atomic_path(path, overwrite) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
    return Path(path)


def write_text(path: PathLike, text: str, overwrite: bool = False) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically; returns the path."""
    return write_bytes(path, text.encode("utf-8"), overwrite)
