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


def test_a_nan_pixel_of_a_raw_frame_is_counted_in_the_frames_own_pixels(tmp_path, rendered):  # noqa: F811
    import json

    from lfdeconv.core.errors import UserError

    files = raw_run_files(tmp_path, rendered)
    raw = np.stack([rendered["raw"], rendered["raw"]]).astype(np.float32)
    raw[1, 40, 50] = np.nan  # one camera pixel; rectification would spread it over many rectified pixels
    raw[1, 41, 50] = np.inf
    write_image(files["raw"], raw, overwrite=True)
    base = raw_mapping(files, tmp_path / "zarr", flat="gain")
    base["output"] = {"dir": str(tmp_path / "zarr"), "format": "zarr"}
    with pytest.raises(UserError, match="1 of 2 frames failed"):
        execute(config_from_mapping(base), quiet=True, engine=EngineOptions(workers=0))
    manifest = (tmp_path / "zarr" / "volume.zarr" / "manifest.jsonl").read_text().splitlines()
    failed = [json.loads(line) for line in manifest[1:] if '"failed"' in line]
    shape = rendered["raw"].shape
    assert [r["t"] for r in failed] == [1]
    assert (f"holds 1 NaN and 1 Inf value(s) among its {shape[0]} x {shape[1]} camera pixels (the first at y=40, "
            "x=50)") in failed[0]["reason"]
    # the same frame in a one-image run: refused before any reconstruction, with the same count
    base = raw_mapping(files, tmp_path / "tif", flat="gain")
    base["data"]["frames"] = [1]
    with pytest.raises(UserError, match=r"frame 1 holds 1 NaN and 1 Inf value\(s\) among its"):
        execute(config_from_mapping(base), quiet=True)
