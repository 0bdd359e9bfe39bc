"""Errors raised by lfdeconv's file readers and writers.

Both derive from built-in exceptions so that callers can catch them broadly, and both carry
messages that say what was wrong with which file and what to do about it.
"""
from __future__ import annotations


class FormatError(ValueError):
    """A file exists but cannot be used: truncated, wrong layout, missing variables, ..."""


class OutputExistsError(FileExistsError):
    """An output path already exists and overwriting was not requested."""
