"""Tiny projectors for the learned-reconstruction tests (seconds, float64)."""
from __future__ import annotations

import pytest
import torch

from lfdeconv import LightFieldProjector

IMAGE = (12, 12)


def smooth_psf(n_z: int = 2, classes: int = 3, kernel: int = 7, seed: int = 0, dtype=torch.float64) -> torch.Tensor:
    """A nonnegative PSF ``(n_z, c, c, k, k)``: Gaussian spots that widen with depth, times random weights."""
    g = torch.Generator().manual_seed(seed)
    r = torch.arange(kernel, dtype=dtype) - kernel // 2
    H = torch.empty(n_z, classes, classes, kernel, kernel, dtype=dtype)
    for z in range(n_z):
        spot = torch.exp(-(r[:, None] ** 2 + r[None, :] ** 2) / (2 * (0.8 + z) ** 2))
        H[z] = spot * (0.5 + torch.rand(classes, classes, kernel, kernel, generator=g, dtype=dtype))
    return H


@pytest.fixture
def projector() -> LightFieldProjector:
    return LightFieldProjector(smooth_psf())
