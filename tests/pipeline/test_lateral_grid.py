"""``scene.lateral_grid``: the default lateral grid of a simulated PSF, and the former default one key away."""
from __future__ import annotations

import pytest

from lfdeconv.config import ConfigError, config_from_mapping
from lfdeconv.config.sections import AUTO_VOXELS_PER_LENSLET
from lfdeconv.pipeline.psf_source import simulated_voxels_per_lenslet
from lfdeconv.pipeline.series import ADDED_KEYS


def _cfg(scene: dict | None = None, psf: dict | None = None, data: dict | None = None):
    return config_from_mapping({"psf": {"simulate": {}, **(psf or {})}, "data": data or {"images": ["frame.tif"]},
                                "scene": {"depths_um": [-3.0, 0.0, 3.0], **(scene or {})}})


def test_auto_is_the_default_and_pixels_is_the_former_behaviour():
    assert _cfg().scene.lateral_grid == "auto"
    assert simulated_voxels_per_lenslet(_cfg(), (7, 7)) == AUTO_VOXELS_PER_LENSLET
    assert simulated_voxels_per_lenslet(_cfg({"lateral_grid": "pixels"}), (7, 7)) is None
    assert simulated_voxels_per_lenslet(_cfg({"voxels_per_lenslet": 3}), (7, 7)) == 3
    assert simulated_voxels_per_lenslet(_cfg({"voxels_per_lenslet": 5, "lateral_grid": "pixels"}), (7, 7)) == 5
    # a lenslet of no more pixels than the auto grid keeps one voxel per pixel
    assert simulated_voxels_per_lenslet(_cfg(), (AUTO_VOXELS_PER_LENSLET,) * 2) is None
    assert simulated_voxels_per_lenslet(_cfg(), (2, 2)) is None
    # a synthetic phantom (the demo) is imaged through the model: its pixel grid
    assert simulated_voxels_per_lenslet(_cfg(data={"synthetic": {}}), (7, 7)) is None
    # the prevedel transpose exists for one voxel per pixel only
    assert simulated_voxels_per_lenslet(_cfg(psf={"transpose_mode": "prevedel"}), (7, 7)) is None


def test_lateral_grid_is_checked_and_hashes_as_before_at_its_default():
    with pytest.raises(ConfigError, match="scene.lateral_grid"):
        _cfg({"lateral_grid": "fine"})
    # hashed apart from the grid before the key existed (pixels), so no pixel-grid store is resumed on it
    assert ADDED_KEYS[("scene", "lateral_grid")] == "pixels"


def test_antialias_keys_default_to_the_update_target_and_are_checked():
    rc = _cfg().reconstruction
    assert (rc.antialias, rc.antialias_target, rc.antialias_model) == (False, "update", "blur")
    assert ADDED_KEYS[("reconstruction", "antialias_target")] == "update"
    assert ADDED_KEYS[("reconstruction", "antialias_model")] == "blur"
    for key, bad in (("antialias_target", "volume"), ("antialias_model", "box")):
        with pytest.raises(ConfigError, match=f"reconstruction.{key}"):
            config_from_mapping({"psf": {"simulate": {}}, "data": {"synthetic": {}},
                                 "scene": {"depths_um": [0.0]}, "reconstruction": {key: bad}})
