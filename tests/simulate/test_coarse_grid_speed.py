"""The simulator's speed paths change no bit of H: with the compiled interpolation and the reused
Bessel matrices switched off (the code before them) the PSF is the same, on the native grid and on
coarser ones (square, hexagonal, voxel centres on pixel centres, inside pixels and on pixel edges)."""
from __future__ import annotations

import pytest
import torch

from lfdeconv.simulate import debye, load_optics, simulate_psf


def _both(monkeypatch, optics, depths, **options):
    with monkeypatch.context() as m:
        m.setattr(debye, "COMPILED_HERMITE", False)
        m.setattr(debye, "REUSE_BESSEL", False)
        before = simulate_psf(optics, depths, **options)
    return before, simulate_psf(optics, depths, **options)


def _assert_same(before, after):
    assert before.supports == after.supports and before.computed_classes == after.computed_classes
    for name in ("H", "collected_fraction", "cropped_energy", "truncated_energy", "clamped_energy"):
        assert torch.equal(getattr(before, name), getattr(after, name)), name


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("pixels, voxels", [
    (7, None),   # the native grid
    (7, 3),      # voxel centres a third of a pixel off their anchors
    (7, 2),
    (11, 5),     # offsets of 0.2 and 0.4 px
    (8, 4),      # centres on pixel edges (not mirrored)
    (9, 3),      # centres on pixel centres: one field for all classes
])
def test_square_grids_are_the_same_bit_for_bit(pixels, voxels, dtype, monkeypatch):
    optics = load_optics("small").replace(pixel_um=45.5 / pixels)
    before, after = _both(monkeypatch, optics, [-3.0, 0.0, 4.0], kernel_shape=(25, 25),
                          voxels_per_lenslet=voxels, dtype=dtype)
    _assert_same(before, after)


def test_the_probed_support_and_the_hexagonal_cell_are_the_same_bit_for_bit(monkeypatch):
    before, after = _both(monkeypatch, "small", [-3.0, 3.0], support_threshold=1e-2, voxels_per_lenslet=3)
    _assert_same(before, after)
    before, after = _both(monkeypatch, "small_hex", [0.0, 3.0], kernel_shape=(25, 25), voxels_per_lenslet=3,
                          dtype=torch.float64)
    _assert_same(before, after)
