"""The on-disk cache of simulated PSFs: hits, misses on every kind of change, corruption, unwritable
folders, and a second `lfdeconv run` that does not simulate."""
from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from lfdeconv.simulate import cache as cache_module
from lfdeconv.simulate import load_optics
from lfdeconv.simulate.cache import cache_dir, cache_key, cached_simulate_psf

DEPTHS = [-3.0, 3.0]
OPTIONS = {"kernel_shape": (15, 15)}


@pytest.fixture
def calls(monkeypatch):
    """Count the simulations that really run."""
    count = {"n": 0}
    real = cache_module.simulate_psf

    def counting(*args, **kwargs):
        count["n"] += 1
        return real(*args, **kwargs)

    monkeypatch.setattr(cache_module, "simulate_psf", counting)
    return count


def test_cache_dir_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("LFDECONV_CACHE_DIR", str(tmp_path / "a"))
    assert cache_dir() == tmp_path / "a"
    monkeypatch.delenv("LFDECONV_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "xdg" / "lfdeconv" / "psf"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_dir() == tmp_path / "home" / ".cache" / "lfdeconv" / "psf"


def test_the_test_suite_never_uses_the_home_cache():
    assert Path(os.environ["LFDECONV_CACHE_DIR"]) != Path.home() / ".cache" / "lfdeconv" / "psf"


def test_hit_returns_the_same_psf_without_simulating(calls):
    first = cached_simulate_psf("small", DEPTHS, **OPTIONS)
    assert not first.hit and first.path is not None and first.path.is_file()
    assert first.describe() == f"simulated (cached at {first.path})"
    second = cached_simulate_psf("small", DEPTHS, **OPTIONS)
    assert calls["n"] == 1
    assert second.hit and second.path == first.path
    assert second.describe() == f"PSF from cache {first.path}"
    a, b = first.psf, second.psf
    assert torch.equal(a.H, b.H) and a.H.dtype == b.H.dtype
    for name in ("collected_fraction", "cropped_energy", "truncated_energy", "clamped_energy"):
        assert torch.equal(getattr(a, name), getattr(b, name))
    assert (a.supports, a.depths_um, a.period, a.oversampling, a.grid, a.voxels_per_lenslet) == \
        (b.supports, b.depths_um, b.period, b.oversampling, b.grid, b.voxels_per_lenslet)
    assert a.voxel_um == b.voxel_um and b.optics == a.optics


def test_explicit_defaults_share_the_entry(calls):
    cached_simulate_psf("small", DEPTHS, **OPTIONS)
    again = cached_simulate_psf("small", DEPTHS, support_threshold=1e-3, dtype="float32", **OPTIONS)
    assert again.hit and calls["n"] == 1


@pytest.mark.parametrize("change", [
    {"optics": {"na": 0.49}},                       # one optics field
    {"optics": {"defocus_offset_um": 0.5}},         # a field with a default
    {"depths": [-3.0, 3.0000001]},                  # a depth, barely
    {"depths": [-3.0]},                             # fewer depths
    {"options": {"kernel_shape": (17, 17)}},        # an option
    {"options": {"use_symmetry": False}},           # another option
    {"options": {"dtype": torch.float64}},          # the dtype
    {"options": {"voxels_per_lenslet": 7}},         # the voxel grid (s = N: the same H, another key)
])
def test_every_change_misses(change, calls):
    base = cached_simulate_psf("small", DEPTHS, **OPTIONS)
    optics = load_optics("small").replace(**change.get("optics", {}))
    other = cached_simulate_psf(optics, change.get("depths", DEPTHS), **{**OPTIONS, **change.get("options", {})})
    assert not other.hit and other.path != base.path and calls["n"] == 2


def test_version_bump_misses(monkeypatch):
    optics = load_optics("small")
    key = cache_key(optics, DEPTHS, **OPTIONS)
    monkeypatch.setattr(cache_module, "SIMULATOR_VERSION", cache_module.SIMULATOR_VERSION + "-next")
    assert cache_key(optics, DEPTHS, **OPTIONS) != key


@pytest.mark.parametrize("damage", ["truncate", "flip", "garbage"])
def test_a_corrupt_entry_is_resimulated_with_a_warning(damage, calls):
    first = cached_simulate_psf("small", DEPTHS, **OPTIONS)
    data = bytearray(first.path.read_bytes())
    if damage == "truncate":
        data = data[: len(data) // 2]
    elif damage == "flip":  # one byte inside H's data, the zip container stays valid
        with np.load(first.path) as z:
            h = z["H"]
        needle = h.tobytes()[4096:4160]
        at = bytes(data).index(needle)
        data[at + 7] ^= 0x5A
    else:
        data = bytearray(b"not a zip file at all")
    first.path.write_bytes(bytes(data))
    with pytest.warns(UserWarning, match="corrupt or truncated"):
        again = cached_simulate_psf("small", DEPTHS, **OPTIONS)
    assert not again.hit and calls["n"] == 2
    assert torch.equal(again.psf.H, first.psf.H)
    third = cached_simulate_psf("small", DEPTHS, **OPTIONS)  # the entry was replaced
    assert third.hit and calls["n"] == 2


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="needs a non-root POSIX user")
def test_a_read_only_folder_only_warns(tmp_path, monkeypatch, calls):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    monkeypatch.setenv("LFDECONV_CACHE_DIR", str(folder / "psf"))
    try:
        with pytest.warns(UserWarning, match="could not write"):
            result = cached_simulate_psf("small", DEPTHS, **OPTIONS)
    finally:
        folder.chmod(0o700)
    assert result.path is None and not result.hit and result.psf.H.shape[-1] == 15


def test_an_unwritable_folder_only_warns(tmp_path, monkeypatch, calls):
    """A cache 'folder' that is a file (as good as a full or read-only disk: every write fails)."""
    blocker = tmp_path / "file"
    blocker.write_text("x")
    monkeypatch.setenv("LFDECONV_CACHE_DIR", str(blocker / "psf"))
    with pytest.warns(UserWarning, match="could not write"):
        result = cached_simulate_psf("small", DEPTHS, **OPTIONS)
    assert result.path is None and "not cached" in result.describe()
    with pytest.warns(UserWarning):
        cached_simulate_psf("small", DEPTHS, **OPTIONS)
    assert calls["n"] == 2


def test_a_failed_write_leaves_no_entry(tmp_path, monkeypatch, calls):
    monkeypatch.setenv("LFDECONV_CACHE_DIR", str(tmp_path / "c"))

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(cache_module.np, "savez", full_disk)
    with pytest.warns(UserWarning, match="No space left"):
        result = cached_simulate_psf("small", DEPTHS, **OPTIONS)
    assert result.path is None
    assert list((tmp_path / "c").iterdir()) == []  # the temporary file was removed


def test_cache_off_neither_reads_nor_writes(tmp_path, monkeypatch, calls):
    monkeypatch.setenv("LFDECONV_CACHE_DIR", str(tmp_path / "off"))
    cached_simulate_psf("small", DEPTHS, cache=False, **OPTIONS)
    cached_simulate_psf("small", DEPTHS, cache=False, **OPTIONS)
    assert calls["n"] == 2 and not (tmp_path / "off").exists()


def test_overrides_are_not_cached(calls):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = cached_simulate_psf("small", DEPTHS, overrides={"na": torch.tensor(0.5, dtype=torch.float64)},
                                     dtype=torch.float64, **OPTIONS)
    assert result.path is None and "overrides" in result.note


def test_unknown_option_is_a_type_error():
    with pytest.raises(TypeError, match="nonsense"):
        cached_simulate_psf("small", DEPTHS, nonsense=1)


def _write_config(path: Path, out: Path, cache: bool = True) -> Path:
    path.write_text(f"""
seed: 0
dtype: float64
psf:
  simulate:
    optics: small
    options: {{kernel_shape: [21, 21]}}
    cache: {str(cache).lower()}
scene:
  depths_um: [-3.0, 3.0]
reconstruction:
  iterations: 2
data:
  synthetic: {{phantom: beads, size: [21, 21], count: 3, photons: 100.0}}
output:
  dir: {out}
""")
    return path


def test_second_run_does_not_simulate(tmp_path, monkeypatch, capsys, calls):
    import tifffile

    from lfdeconv.cli.app import main

    monkeypatch.setenv("LFDECONV_CACHE_DIR", str(tmp_path / "cache"))
    assert main(["run", str(_write_config(tmp_path / "run1.yaml", tmp_path / "out1"))]) == 0
    first = capsys.readouterr().out
    assert calls["n"] == 1 and "simulated (cached at " + str(tmp_path / "cache") in first

    def refuse(*args, **kwargs):
        raise AssertionError("the second run simulated again")

    monkeypatch.setattr(cache_module, "simulate_psf", refuse)
    assert main(["run", str(_write_config(tmp_path / "run2.yaml", tmp_path / "out2"))]) == 0
    second = capsys.readouterr().out
    assert "PSF from cache " + str(tmp_path / "cache") in second
    v1 = tifffile.imread(tmp_path / "out1" / "volume.tif")
    v2 = tifffile.imread(tmp_path / "out2" / "volume.tif")
    assert np.array_equal(v1, v2)

    count = {"n": 0}

    def counting(*args, **kwargs):
        count["n"] += 1
        from lfdeconv.simulate.psf import simulate_psf
        return simulate_psf(*args, **kwargs)

    monkeypatch.setattr(cache_module, "simulate_psf", counting)
    assert main(["run", str(_write_config(tmp_path / "run3.yaml", tmp_path / "out3", cache=False))]) == 0
    assert count["n"] == 1 and "simulated (not cached: psf.simulate.cache is off)" in capsys.readouterr().out
