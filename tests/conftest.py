"""Shared, seeded fixtures. No test uses global unseeded randomness."""
from __future__ import annotations

import numpy as np
import pytest
import torch


@pytest.fixture(autouse=True)
def _psf_cache_in_tmp(tmp_path_factory, monkeypatch) -> None:
    """Every test (and the processes it starts) caches simulated PSFs in its own temporary folder,
    never in the user's ~/.cache."""
    monkeypatch.setenv("LFDECONV_CACHE_DIR", str(tmp_path_factory.mktemp("psf-cache")))


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20211)


@pytest.fixture
def gen() -> torch.Generator:
    return torch.Generator().manual_seed(20211)


def random_psf(shape, gen: torch.Generator, dtype=torch.float64) -> torch.Tensor:
    """A nonnegative random PSF of the given 5-D shape."""
    return torch.rand(shape, generator=gen, dtype=dtype)
