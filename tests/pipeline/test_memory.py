"""The up-front memory estimate counts the FFT strategy's PSF spectra; the config key that picks the strategy."""
from __future__ import annotations

import pytest

from lfdeconv.config import ConfigError, config_from_mapping
from lfdeconv.core.voxel_grid import voxel_grid
from lfdeconv.pipeline.memory import run_memory
from lfdeconv.projector import fft as fft_path

MINIMAL = {"psf": {"file": "psf.npz"}, "data": {"images": ["img.tif"]}}


def test_run_memory_counts_the_spectra_of_the_fft_strategy():
    direct = run_memory((2, 3, 3, 7, 7), (12, 15), 4)
    fft = run_memory((2, 3, 3, 7, 7), (12, 15), 4, strategy="fft")
    geometry = fft_path.fft_geometry(voxel_grid((3, 3)), (7, 7), (12, 15), 2)
    assert direct["spectra"] == 0 and fft["spectra"] == fft_path.spectra_nbytes(geometry, 4) > 0
    assert fft["total"] == direct["total"] + fft["spectra"]
    assert run_memory((2, 3, 3, 7, 7), (12, 15), 4, strategy="auto")["spectra"] == 0  # auto runs direct there


def test_run_memory_of_the_full_frame_with_auto_counts_the_spectra():
    # issue 18's frame: 30 depths, 3 voxels per 15-px lenslet, 181² kernels, 2040² pixels: about 5 GB in float32
    est = run_memory((30, 3, 3, 181, 181), (2040, 2040), 4, strategy="auto", lenslet_period=(15, 15))
    assert 4e9 < est["spectra"] < 6e9
    assert run_memory((30, 3, 3, 181, 181), (2040, 2040), 4, strategy="direct", lenslet_period=(15, 15))["spectra"] == 0


def test_psf_strategy_is_a_checked_config_key():
    assert config_from_mapping(MINIMAL, base_dir="/base").psf.strategy == "auto"
    cfg = config_from_mapping(MINIMAL, ["psf.strategy=fft"], base_dir="/base")
    assert cfg.psf.strategy == "fft"
    with pytest.raises(ConfigError, match="psf.strategy"):
        config_from_mapping(MINIMAL, ["psf.strategy=fourier"], base_dir="/base")
    with pytest.raises(ConfigError, match="psf.strategy"):
        config_from_mapping(MINIMAL, ["psf.strategy=fft", "psf.transpose_mode=prevedel"], base_dir="/base")
