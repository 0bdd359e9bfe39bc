"""A series of raw camera frames runs through the store path: one lattice, each frame rectified on its own."""
from __future__ import annotations

import numpy as np
import pytest
import zarr

from lfdeconv.config import config_from_mapping
from lfdeconv.io import read_volume, write_image
from lfdeconv.pipeline.engine import EngineOptions
from lfdeconv.pipeline.run import execute

from tests.raw.test_sensor import raw_mapping, raw_run_files, rendered  # noqa: F401  (the module's fixture)


@pytest.mark.parametrize("background", [20.0, "auto"])
def test_a_raw_series_in_a_store_equals_the_per_frame_tiffs(tmp_path, rendered, background):  # noqa: F811
    flat = "gain"
    files = raw_run_files(tmp_path, rendered)
    rng = np.random.default_rng(1)
    write_image(files["raw"], np.stack([rendered["raw"], rng.poisson(rendered["raw"])]).astype(np.float32),
                overwrite=True)
    base = raw_mapping(files, tmp_path / "tif", flat=flat)
    base["scene"]["background"] = background  # "auto": both formats estimate it from the first frame
    execute(config_from_mapping(base), quiet=True)
    base["output"] = {"dir": str(tmp_path / "zarr"), "format": "zarr"}
    metrics = execute(config_from_mapping(base), quiet=True, engine=EngineOptions(workers=0))
    store = zarr.open_array(str(tmp_path / "zarr" / "volume.zarr" / "0"), mode="r")
    assert store.shape[0] == 2 and metrics["raw"]["flat"] == flat
    assert (tmp_path / "zarr" / "lattice.yaml").is_file() and not (tmp_path / "zarr" / "rectified.tif").exists()
    for t in range(2):
        vol, _ = read_volume(tmp_path / "tif" / f"volume_t{t:04d}.tif")
        np.testing.assert_array_equal(store[t], vol)
