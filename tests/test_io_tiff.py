"""ImageJ TIFF volumes and images: round trips keep values and metadata; bad files are refused."""
from __future__ import annotations

import numpy as np
import pytest
import tifffile

from lfdeconv.io import FormatError, OutputExistsError, read_image, read_volume, tiff_info, write_image, write_volume


def test_volume_round_trip_keeps_values_spacing_and_depths(tmp_path, rng):
    vol = rng.random((4, 9, 11)).astype(np.float32)
    depths = [-30.0, -10.0, 5.0, 20.0]  # uneven on purpose
    p = write_volume(tmp_path / "v.tif", vol, voxel_um=(7.5, 0.25, 0.5), depths_um=depths, metadata={"note": "x"})
    back, info = read_volume(p)
    np.testing.assert_array_equal(back, vol)
    assert info.axes == "ZYX" and info.imagej
    assert info.spacing_um == pytest.approx((7.5, 0.25, 0.5))
    assert info.unit == "um"
    assert info.depths_um == tuple(depths)
    assert info.metadata["note"] == "x"
    # an independent reader sees an ImageJ hyperstack with the calibration
    with tifffile.TiffFile(p) as tif:
        assert tif.is_imagej
        assert tif.imagej_metadata["spacing"] == pytest.approx(7.5)
        assert tif.series[0].axes == "ZYX"


def test_volume_float64_is_stored_as_float32_and_tensor_accepted(tmp_path):
    import torch

    vol = torch.arange(2 * 3 * 4, dtype=torch.float64).reshape(2, 3, 4)
    back, _ = read_volume(write_volume(tmp_path / "v.tif", vol))
    assert back.dtype == np.float32
    np.testing.assert_array_equal(back, vol.numpy().astype(np.float32))


def test_single_plane_volume_keeps_its_z_axis(tmp_path, rng):
    vol = rng.random((1, 5, 6)).astype(np.float32)
    back, _ = read_volume(write_volume(tmp_path / "v.tif", vol, depths_um=[3.0]))
    assert back.shape == (1, 5, 6)


@pytest.mark.parametrize("shape", [(6, 7), (3, 6, 7)])
def test_image_round_trip(tmp_path, rng, shape):
    img = rng.integers(0, 60000, size=shape).astype(np.uint16)
    p = write_image(tmp_path / "i.tif", img, pixel_um=(1.5, 2.0), frame_interval_s=0.1 if len(shape) == 3 else None)
    back, info = read_image(p)
    np.testing.assert_array_equal(back, img)
    assert back.dtype == np.uint16
    assert info.spacing_um == pytest.approx((1.5, 2.0))
    assert info.axes == ("YX" if len(shape) == 2 else "TYX")


def test_existing_output_is_not_clobbered(tmp_path):
    p = tmp_path / "v.tif"
    p.write_bytes(b"precious")
    with pytest.raises(OutputExistsError, match="already exists.*--overwrite"):
        write_volume(p, np.zeros((2, 3, 3), np.float32))
    assert p.read_bytes() == b"precious"
    write_volume(p, np.ones((2, 3, 3), np.float32), overwrite=True)
    assert read_volume(p)[0].sum() == 18
    assert [q.name for q in tmp_path.iterdir()] == ["v.tif"]  # no temporary file left behind


@pytest.mark.parametrize("fraction", [0.3, 0.7, 0.97])
def test_truncated_tiff_is_refused(tmp_path, rng, fraction):
    p = write_volume(tmp_path / "v.tif", rng.random((5, 16, 16)).astype(np.float32))
    data = p.read_bytes()
    bad = tmp_path / "bad.tif"
    bad.write_bytes(data[: int(len(data) * fraction)])
    with pytest.raises(FormatError, match="truncated|not a readable TIFF"):
        read_volume(bad)


def test_garbage_is_not_a_tiff(tmp_path):
    p = tmp_path / "x.tif"
    p.write_bytes(b"hello, this is not a tiff at all" * 10)
    with pytest.raises(FormatError, match="not a readable TIFF"):
        tiff_info(p)


def test_wrong_number_of_dimensions(tmp_path, rng):
    p = tmp_path / "tz.tif"
    tifffile.imwrite(p, rng.random((2, 3, 5, 6)).astype(np.float32), imagej=True, metadata={"axes": "TZYX"})
    with pytest.raises(FormatError, match="3 dimensions"):
        read_volume(p)
    with pytest.raises(FormatError, match=r"\(t, y, x\)"):
        read_image(p)
    q = tmp_path / "img.tif"
    tifffile.imwrite(q, rng.random((5, 6)).astype(np.float32))
    with pytest.raises(FormatError, match="3 dimensions"):
        read_volume(q)


def test_rgb_image_is_refused(tmp_path):
    p = tmp_path / "rgb.tif"
    tifffile.imwrite(p, np.zeros((5, 6, 3), np.uint8), photometric="rgb")
    with pytest.raises(FormatError, match="RGB"):
        read_image(p)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such file"):
        read_image(tmp_path / "nope.tif")


@pytest.mark.parametrize("unit, resolution, spacing, expected", [
    ("nm", 1 / 100.0, 500.0, (0.5, 0.1, 0.1)),      # Fiji calibrated in nanometres
    ("micron", 2.0, 2.0, (2.0, 0.5, 0.5)),
    ("\\u00B5m", 4.0, 1.0, (1.0, 0.25, 0.25)),      # how ImageJ escapes µm in the description
    ("pixel", 2.0, 1.0, None),                        # no physical calibration
])
def test_imagej_units_are_converted_to_micrometres(tmp_path, unit, resolution, spacing, expected):
    p = tmp_path / "v.tif"
    tifffile.imwrite(p, np.zeros((2, 4, 4), np.float32), imagej=True, resolution=(resolution, resolution),
                     metadata={"axes": "ZYX", "unit": unit, "spacing": spacing})
    info = tiff_info(p)
    if expected is None:
        assert info.spacing_um is None
    else:
        assert info.spacing_um == pytest.approx(expected) and info.unit == "um"


def test_tiff_resolution_in_inches_is_converted(tmp_path):
    p = tmp_path / "i.tif"
    tifffile.imwrite(p, np.zeros((4, 4), np.uint16), resolution=(100.0, 50.0), resolutionunit="INCH")
    assert tiff_info(p).spacing_um == pytest.approx((508.0, 254.0))  # (dy, dx): 25400 µm / pixels per inch
