"""File formats: ImageJ TIFF volumes and images, PSF files (npz, TIFF, MATLAB v5/v7.3), atomic writes."""
from lfdeconv.io.atomic import atomic_path, check_output, write_bytes, write_text
from lfdeconv.io.errors import FormatError, OutputExistsError
from lfdeconv.io.psf_files import (HT_AXES, PSF_AXES, PsfFile, PsfWriter, ca_index_from_support, kernel_bounding_box, open_psf,
                        psf_format, read_psf, write_matlab, write_psf)
from lfdeconv.io.tiff import (TiffInfo, image_frames, open_tiff, read_frame, read_image, read_volume, tiff_info, write_image,
                   write_volume)

__all__ = [
    "FormatError", "OutputExistsError", "atomic_path", "check_output", "write_bytes", "write_text",
    "PSF_AXES", "HT_AXES", "PsfFile", "PsfWriter", "open_psf", "read_psf", "write_psf", "write_matlab",
    "psf_format", "ca_index_from_support", "kernel_bounding_box",
    "TiffInfo", "open_tiff", "tiff_info", "read_volume", "write_volume", "read_image", "write_image",
    "image_frames", "read_frame",
]
