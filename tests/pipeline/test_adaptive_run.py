"""Runs on a depth-adaptive grid (``scene.voxels_per_lenslet`` a list or ``adaptive``): PSFs per group, TIFF on the finest grid."""
from __future__ import annotations

import numpy as np
import pytest
import tifffile

from lfdeconv.config import config_from_mapping
from lfdeconv.config.schema import ConfigError
from lfdeconv.pipeline import execute

PIXEL_UM = 6.5 / 20.0  # the small preset: 6.5 µm pixels at 20x, 7-pixel lenslets


def _mapping(tmp_path, voxels, **scene):
    return {
        "seed": 0, "dtype": "float32",
        "psf": {"simulate": {"optics": "small", "options": {"kernel_shape": [21, 21]}}},
        "scene": {"depths_um": [-6.0, 0.0, 6.0], "background": 1.0, "voxels_per_lenslet": voxels, **scene},
        "reconstruction": {"method": "rl", "iterations": 3},
        "data": {"synthetic": {"phantom": "beads", "size": [30, 30], "count": 3, "photons": 100.0}},
        "output": {"dir": str(tmp_path / "run"), "figure": None},
    }


def test_a_run_on_a_list_of_grids_writes_the_finest_grid(tmp_path):
    metrics = execute(config_from_mapping(_mapping(tmp_path, [3, 1, 5])), quiet=True)
    assert metrics["voxels_per_lenslet"] == [[3, 3], [1, 1], [5, 5]]
    assert metrics["depth_groups"] == [[0], [1], [2]]
    assert [shape[1:3] for shape in metrics["psf_shape"]] == [[3, 3], [1, 1], [5, 5]]
    assert metrics["voxel_um"][1:] == pytest.approx([PIXEL_UM * 7 / 5] * 2)  # the finest grid, 5 voxels per lenslet
    volume = tifffile.imread(tmp_path / "run" / "volume.tif")
    truth = tifffile.imread(tmp_path / "run" / "truth.tif")
    assert volume.shape == truth.shape == (3, 21, 21)  # 30 px = 4 lenslets + 2 px; s = 5 anchors 0, 2, 3, 4, 6: 4·5 + 1
    assert np.isfinite(volume).all() and volume.min() >= 0
    assert volume[1].reshape(-1).std() > 0  # the coarse plane is shown, replicated, on the finest grid
    assert metrics["psnr_db"] > 0  # scored against the truth on the finest grid


def test_adaptive_picks_the_grids_from_the_optics(tmp_path):
    from lfdeconv.simulate import load_optics
    from lfdeconv.simulate.voxel_rule import adaptive_voxels

    metrics = execute(config_from_mapping(_mapping(tmp_path, "adaptive")), quiet=True)
    expected = adaptive_voxels(load_optics("small"), [-6.0, 0.0, 6.0])
    assert [s[1] for s in metrics["voxels_per_lenslet"]] == expected


@pytest.mark.parametrize("change,match", [
    ({"scene": {"voxels_per_lenslet": [3, 3]}}, "2 values for 3 depths"),
    ({"scene": {"voxels_per_lenslet": "fine"}}, "or adaptive"),
    ({"scene": {"voxels_per_lenslet": [3, 0, 3]}}, "voxels_per_lenslet"),
    ({"output": {"format": "zarr"}}, "TIFF volumes only"),
    ({"output": {"figure": "f.png"}}, "output.figure"),
    ({"psf": {"save": "psf.h5"}}, "psf.save"),
    ({"reconstruction": {"antialias": True}}, "anti-aliasing"),
])
def test_what_an_adaptive_grid_does_not_combine_with_is_refused(tmp_path, change, match):
    mapping = _mapping(tmp_path, [3, 1, 3])
    for section, values in change.items():
        mapping[section] = {**mapping[section], **values}
    with pytest.raises(ConfigError, match=match):
        config_from_mapping(mapping)


def test_a_list_with_more_voxels_than_pixels_is_refused_naming_the_key(tmp_path):
    with pytest.raises(ConfigError, match="voxels_per_lenslet: 8 is more than the 7 pixels"):
        execute(config_from_mapping(_mapping(tmp_path, [3, 8, 3])), quiet=True)
