"""Errors raised by lfdeconv's file readers and writers.

Both derive from built-in exceptions so that callers can catch them broadly, and both carry
messages that say what was wrong with which file and what to do about it.
"""
from __future__ import annotations

import os
from pathlib import Path


class FormatError(ValueError):
    """A file exists but cannot be used: truncated, wrong layout, missing variables, ..."""


class OutputExistsError(FileExistsError):
    """An output path already exists and overwriting was not requested."""


def require_file(path: str | os.PathLike, what: str = "", hint: str = "") -> Path:
    """``path`` as a :class:`Path` if it is a file; else a clear error.

    Raises :class:`IsADirectoryError` for a folder and :class:`FileNotFoundError` for a missing
    path. ``what`` prefixes the message (a config key, for example ``"psf.file: "``); ``hint`` is
    appended in parentheses.
    """
    p = Path(path)
    tail = f" ({hint})" if hint else ""
    if p.is_dir():
        raise IsADirectoryError(f"{what}{p} is a folder; give a file{tail}")
    if not p.is_file():
        raise FileNotFoundError(f"{what}{p}: no such file{tail}")
    return p
