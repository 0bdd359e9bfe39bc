"""A uniform slab at the native focal plane comes out without the lenslet grid under the anti-aliasing
filter on RL's update (``reconstruction.antialias: true``), where plain Richardson–Lucy shows it."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from lfdeconv import LightFieldProjector
from lfdeconv.reconstruct import RichardsonLucy
from lfdeconv.reconstruct.antialias import widths_for_optics
from lfdeconv.reconstruct.metrics import harmonic_share
from lfdeconv.simulate import load_optics, simulate_psf
from lfdeconv.simulate.scenes import VolumeGrid, make_scene

DEPTHS = [-3.0, 0.0, 3.0]


def make_slab_image():
    """A 1 µm uniform slab at z = 0 (finer depths than the reconstruction's: z = ±1 µm too), 9 × 9 lenslets, Poisson."""
    optics = load_optics("small")
    N = optics.period[1]
    fine = [-4.0, -3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0, 4.0]
    H = simulate_psf(optics, fine, support_threshold=1e-2, dtype=torch.float64).H
    Y = 9 * N
    px = optics.voxel_pitch_um[1]
    grid = VolumeGrid.regular((len(fine), Y, Y), (1.0, px, px))
    truth = make_scene("uniform_slab", grid.extent_um, z_um=0.0, thickness_um=1.0).render(grid)
    clean = LightFieldProjector(H).forward_project(torch.from_numpy(truth))
    clean = clean * (300.0 / float(clean.max()))
    image = torch.poisson(clean + 5.0, generator=torch.Generator().manual_seed(0))
    return optics, image


@pytest.fixture(scope="module")
def slab_image():
    return make_slab_image()


def native_share(optics, image, s: int | None, antialias: bool, target: str = "update", model: str = "blur") -> float:
    N = optics.period[1]
    psf = simulate_psf(optics, DEPTHS, support_threshold=1e-2, dtype=torch.float64,
                       voxels_per_lenslet=None if s is None or s >= N else s)
    P = LightFieldProjector(psf.H, background=5.0, lenslet_period=optics.period)
    widths = widths_for_optics(optics, DEPTHS, psf.voxel_um, model=model) if antialias else None
    volume = RichardsonLucy(P, max_iter=30, antialias=antialias, antialias_widths=widths, antialias_target=target)(image)
    period = N if s is None else min(s, N)
    return harmonic_share(volume[DEPTHS.index(0.0)].numpy(), period)


def test_uniform_slab_comes_out_without_a_grid_under_the_filtered_update(slab_image):
    """``reconstruction.antialias: true`` (the filter on RL's update, blur widths) removes the lenslet grid
    that plain RL puts into a uniform slab (measured: 11.8 % of the native plane's power at the lenslet
    harmonics against 0.01 %; a grid of 4 voxels per lenslet alone leaves 22 %, docs/guides/quality.md)."""
    optics, image = slab_image
    plain = native_share(optics, image, None, antialias=False)
    filtered = native_share(optics, image, None, antialias=True, target="update", model="blur")
    assert plain > 0.05
    assert filtered < 0.01
