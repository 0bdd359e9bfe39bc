"""What a run writes about depth: the z convention and order (``output.z_order``), the anti-aliasing widths
from the optics (``reconstruction.antialias``), and the depth checks (``scene.depths_um``, a PSF file's depths)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import zarr

from lfdeconv.cli.app import main
from lfdeconv.config import ConfigError, config_from_mapping
from lfdeconv.io import read_volume, write_image, write_psf
from lfdeconv.io.tiff import Z_CONVENTION
from lfdeconv.pipeline.context import Stages
from lfdeconv.pipeline.run import execute
from lfdeconv.reconstruct.antialias import widths_for_optics
from lfdeconv.simulate import load_optics

DEPTHS = [-4.0, 0.0, 4.0]


@pytest.fixture(scope="module")
def _shared_cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("psf-cache-outputs")


@pytest.fixture(autouse=True)
def _one_psf_cache(_psf_cache_in_tmp, _shared_cache, monkeypatch) -> None:
    """The tests of this module simulate one PSF; they share its cache (still a temporary folder)."""
    monkeypatch.setenv("LFDECONV_CACHE_DIR", str(_shared_cache))


def _synthetic(tmp_path: Path, name: str, **sections) -> dict:
    """A tiny simulated run: ``small`` optics (7 px lenslets), 3 depths, a 21 x 21 phantom, 3 RL iterations."""
    mapping = {"psf": {"simulate": {"optics": "small", "options": {"support_threshold": 1e-2}}},
               "scene": {"depths_um": DEPTHS}, "data": {"synthetic": {"size": [21, 21], "count": 3}},
               "reconstruction": {"method": "rl", "iterations": 3}, "output": {"dir": str(tmp_path / name)}}
    for key, value in sections.items():
        mapping[key] = {**mapping.get(key, {}), **value}
    return mapping


def _run(mapping: dict, **kwargs) -> dict:
    return execute(config_from_mapping(mapping), quiet=True, **kwargs)


def test_napari_lf_order_reverses_the_planes_and_their_depths_and_the_default_is_unchanged(tmp_path):
    m_default = _run(_synthetic(tmp_path, "a"))
    m_napari = _run(_synthetic(tmp_path, "b", output={"z_order": "napari-lf"}))
    for name in ("volume.tif", "truth.tif"):
        ours, info = read_volume(tmp_path / "a" / name)
        theirs, info_n = read_volume(tmp_path / "b" / name)
        np.testing.assert_array_equal(theirs, ours[::-1])
        assert info.depths_um == tuple(DEPTHS) and info_n.depths_um == tuple(DEPTHS[::-1])
        assert info.metadata["z_order"] == "lfdeconv" and info_n.metadata["z_order"] == "napari-lf"
        assert info.metadata["z_convention"] == info_n.metadata["z_convention"] == Z_CONVENTION
        assert "farther from the objective" in Z_CONVENTION and "native focal plane" in Z_CONVENTION
        assert info.spacing_um == info_n.spacing_um and info.spacing_um[0] == pytest.approx(4.0)
    assert m_default["z"]["order"] == "lfdeconv" and m_default["z"]["volume_depths_um"] == DEPTHS
    assert m_napari["z"]["order"] == "napari-lf" and m_napari["z"]["volume_depths_um"] == DEPTHS[::-1]
    assert m_napari["depths_um"] == DEPTHS  # the PSF's depths, lfdeconv's order
    on_disk = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert on_disk["z"]["convention"] == Z_CONVENTION and on_disk["z"]["volume_depths_um"] == DEPTHS[::-1]


def test_z_order_is_validated_naming_the_key(tmp_path):
    with pytest.raises(ConfigError, match="output.z_order"):
        config_from_mapping(_synthetic(tmp_path, "a", output={"z_order": "reversed"}))
    with pytest.raises(ConfigError, match="output.z_order: napari-lf is written for output.format tiff"):
        config_from_mapping(_synthetic(tmp_path, "a", output={"z_order": "napari-lf", "format": "zarr"}))


PIXELS = {"lateral_grid": "pixels"}  # one voxel per pixel: widths in pixels


def test_antialias_alone_takes_its_widths_from_the_optics_and_equals_them_given_by_hand(tmp_path):
    auto = _run(_synthetic(tmp_path, "auto", scene=PIXELS, reconstruction={"antialias": True}))
    optics = load_optics("small")
    widths = [list(w) for w in widths_for_optics(optics, DEPTHS, optics.voxel_pitch_um)]
    assert widths[1] == pytest.approx([7.0, 7.0])  # the lenslet pitch at the native plane, in voxels
    assert np.allclose(auto["antialias_widths"], widths, rtol=1e-12, atol=0)
    hand = _run(_synthetic(tmp_path, "hand", scene=PIXELS, reconstruction={"options": {"antialias": True,
                                                                          "antialias_widths": widths}}))
    old_key = _run(_synthetic(tmp_path, "old", scene=PIXELS, reconstruction={"options": {"antialias": True}}))
    plain = _run(_synthetic(tmp_path, "plain", scene=PIXELS))
    vol = {k: read_volume(tmp_path / k / "volume.tif")[0] for k in ("auto", "hand", "old", "plain")}
    np.testing.assert_array_equal(vol["auto"], vol["hand"])
    np.testing.assert_array_equal(vol["auto"], vol["old"])
    assert not np.allclose(vol["auto"], vol["plain"])  # the filter ran
    assert "antialias_widths" not in hand and "antialias_widths" not in plain
    # widths by hand win over the optics
    other = [[1.0, 1.0], [3.0, 3.0], [1.0, 1.0]]
    _run(_synthetic(tmp_path, "other", scene=PIXELS, reconstruction={"antialias": True, "options": {"antialias_widths": other}}))
    assert not np.array_equal(read_volume(tmp_path / "other" / "volume.tif")[0], vol["auto"])


def _psf_file(tmp_path: Path, rng, depths=(-1.0, 1.0), metadata=None) -> Path:
    H = np.zeros((len(depths), 3, 3, 7, 7), np.float32)
    H[:, :, :, 2:5, 2:5] = rng.random((len(depths), 3, 3, 3, 3))
    return write_psf(tmp_path / "psf.npz", H, "H", depths_um=list(depths),
                     metadata=metadata or {"voxel_um": [0.5, 0.5]}, overwrite=True)


def _file_run(tmp_path: Path, rng, **sections) -> dict:
    _psf_file(tmp_path, rng)
    write_image(tmp_path / "series.tif", rng.poisson(20.0, size=(2, 12, 15)).astype(np.uint16))
    mapping = {"psf": {"file": str(tmp_path / "psf.npz")}, "scene": {"background": 1.0},
               "reconstruction": {"method": "rl", "iterations": 2, "antialias": True},
               "data": {"images": [str(tmp_path / "series.tif")]}, "output": {"dir": str(tmp_path / "out")}}
    for key, value in sections.items():
        mapping[key] = {**mapping.get(key, {}), **value}
    return mapping


def test_antialias_with_a_psf_file_without_optics_is_refused_before_the_psf_is_read(tmp_path, rng):
    def no_psf(ctx, source):
        raise AssertionError("the PSF was read before the refusal")

    mapping = _file_run(tmp_path, rng)
    with pytest.raises(ConfigError) as err:
        _run(mapping, stages=Stages(load_psf=no_psf))
    msg = str(err.value)
    assert "\n" not in msg and "reconstruction.antialias" in msg and "antialias_widths" in msg and "optics" in msg
    assert not (tmp_path / "out" / "volume_t0000.tif").exists()
    # widths by hand need no optics
    mapping["reconstruction"]["options"] = {"antialias_widths": [2.0, 2.0]}
    assert _run(mapping)["frames"][0]["iterations"] == 2


def test_antialias_in_a_series_fails_up_front_in_one_line_and_leaves_no_store(tmp_path, rng, capsys):
    mapping = _file_run(tmp_path, rng, output={"format": "zarr"})
    cfg = tmp_path / "run.yaml"
    cfg.write_text(json.dumps(mapping))
    capsys.readouterr()
    assert main(["run", str(cfg), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1 and "antialias_widths" in err, err
    assert not (tmp_path / "out" / "volume.zarr").exists()


def test_a_series_store_states_the_z_convention(tmp_path, rng):
    mapping = _file_run(tmp_path, rng, output={"format": "zarr"}, reconstruction={"antialias": False})
    _run(mapping)
    attrs = dict(zarr.open_group(str(tmp_path / "out" / "volume.zarr"), mode="r").attrs)
    assert attrs["lfdeconv"]["z_convention"] == Z_CONVENTION and attrs["lfdeconv"]["z_order"] == "lfdeconv"
    assert "multiscales" in attrs
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["z"]["order"] == "lfdeconv" and metrics["z"]["volume_depths_um"] == [-1.0, 1.0]


@pytest.mark.parametrize("depths, why", [([4.0, 0.0, -4.0], "increasing order"), ([-4.0, 0.0, -4.0], "distinct"),
                                         ([0.0, 4.0, 2.0], "increasing order")])
def test_unsorted_or_repeated_depths_are_refused_naming_the_key(tmp_path, depths, why):
    with pytest.raises(ConfigError, match=f"scene.depths_um: .*{why}"):
        config_from_mapping(_synthetic(tmp_path, "a", scene={"depths_um": depths}))


def test_a_psf_file_with_unsorted_depths_is_refused_unless_the_depths_select_its_planes(tmp_path, rng):
    mapping = _file_run(tmp_path, rng, reconstruction={"antialias": False})
    _psf_file(tmp_path, rng, depths=(1.0, -1.0))
    with pytest.raises(ConfigError, match="psf.file: .* out of increasing order"):
        _run(mapping)
    mapping["scene"]["depths_um"] = [-1.0, 1.0]  # the planes read in this order: file plane 1, then 0
    metrics = _run(mapping)
    assert metrics["depths_um"] == [-1.0, 1.0]
    assert read_volume(tmp_path / "out" / "volume_t0000.tif")[1].depths_um == (-1.0, 1.0)
