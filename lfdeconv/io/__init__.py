"""File formats: ImageJ TIFF volumes and images, PSF files (npz, TIFF, MATLAB v5/v7.3), atomic writes.

=================================  ==================================================================
:mod:`lfdeconv.io.psf_meta`        the PSF formats: axes, format record, MATLAB orders, ``CAindex``
:mod:`lfdeconv.io.psf_files`       reading PSF files: :func:`open_psf`, :class:`PSFFile`, :func:`read_psf`
:mod:`lfdeconv.io.psf_write`       writing them: :class:`PSFWriter`, :func:`write_psf`, :func:`write_matlab`
:mod:`lfdeconv.io.psf_memmap`      memory-mapped npz members, releasing a memory map's pages
:mod:`lfdeconv.io.tiff`            ImageJ TIFF volumes and images
:mod:`lfdeconv.io.zarr_store`      Zarr stores of a time series
:mod:`lfdeconv.io.frames`          the frames of a series: TIFF stacks, folders, Zarr arrays
:mod:`lfdeconv.io.atomic`          atomic writes, output checks
:mod:`lfdeconv.io.errors`          :class:`FormatError`, :class:`OutputExistsError`
=================================  ==================================================================

``PsfFile`` and ``PsfWriter`` are the former names of :class:`PSFFile` and :class:`PSFWriter`
(deprecated: they warn and give the same classes).
"""
import warnings
from typing import Any

from lfdeconv.io.atomic import atomic_path, check_output, write_bytes, write_text
from lfdeconv.io.errors import FormatError, OutputExistsError
from lfdeconv.io.psf_files import PSFFile, open_psf, read_psf
from lfdeconv.io.psf_meta import HT_AXES, PSF_AXES, ca_index_from_support, kernel_bounding_box, psf_format
from lfdeconv.io.psf_write import PSFWriter, write_matlab, write_psf
from lfdeconv.io.tiff import (TiffInfo, image_frames, open_tiff, read_frame, read_image, read_volume, tiff_info, write_image,
                   write_volume)

__all__ = [
    "FormatError", "OutputExistsError", "atomic_path", "check_output", "write_bytes", "write_text",
    "PSF_AXES", "HT_AXES", "PSFFile", "PSFWriter", "open_psf", "read_psf", "write_psf", "write_matlab",
    "psf_format", "ca_index_from_support", "kernel_bounding_box",
    "TiffInfo", "open_tiff", "tiff_info", "read_volume", "write_volume", "read_image", "write_image",
    "image_frames", "read_frame",
]

_FORMER_NAMES = {"PsfFile": "PSFFile", "PsfWriter": "PSFWriter"}


def __getattr__(name: str) -> Any:
    """The former class names ``PsfFile`` and ``PsfWriter``: warn and give the classes."""
    if name in _FORMER_NAMES:
        new = _FORMER_NAMES[name]
        warnings.warn(f"lfdeconv.io.{name} is deprecated; use lfdeconv.io.{new}", DeprecationWarning, stacklevel=2)
        return globals()[new]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
