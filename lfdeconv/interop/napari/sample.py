"""Sample data: napari-LF's vesicle (``examples/guv``, BSD-3-Clause): the raw light field and its white image.

The files are read from the repository's ``examples/guv`` (an editable install); the layers carry
the camera pixel size (6.5 µm) as their scale.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = ["GUV_DIR", "guv_sample"]

#: the vesicle's folder in the repository
GUV_DIR = Path(__file__).resolve().parents[3] / "examples" / "guv"
_FILES = {"GUV light field": "Lightfield_GUVExperim1.tif", "GUV white image": "Radiometry_GUVExperim1.tif"}
_PIXEL_UM = 6.5  # the camera's pixel (examples/guv/metadata.txt)


def guv_sample() -> list[tuple[Any, dict[str, Any], str]]:
    """The vesicle's raw frame and white image as two image layers."""
    from lfdeconv.io import read_image

    if not all((GUV_DIR / f).is_file() for f in _FILES.values()):
        raise FileNotFoundError(f"the vesicle's files are not in {GUV_DIR}; the sample needs the repository's "
                                "examples/guv (an editable install, pip install -e .)")
    layers = []
    for name, file in _FILES.items():
        data, _ = read_image(GUV_DIR / file)
        layers.append((data, {"name": name, "scale": (_PIXEL_UM, _PIXEL_UM),
                              "metadata": {"path": str(GUV_DIR / file)}}, "image"))
    return layers
