"""The depth-adaptive rule: the fewest voxels per lenslet whose voxel resolves the light field's sampling period."""
from __future__ import annotations

import math

import pytest

from lfdeconv.reconstruct.antialias import sampling_period_um
from lfdeconv.simulate import load_optics
from lfdeconv.simulate.voxel_rule import adaptive_voxels, lenslets_sampling

DEPTHS = [-9.0, -4.5, -2.0, -0.5, 0.0, 0.3, 1.5, 3.0, 6.0, 20.0]


@pytest.mark.parametrize("minimum,oversample", [(1, 1.0), (2, 1.0), (3, 1.0), (1, 2.0), (2, 0.5)])
def test_each_depth_gets_the_fewest_voxels_that_resolve_its_sampling_period(minimum, oversample):
    optics = load_optics("small")
    N = optics.period[1]
    pitch = N * optics.voxel_pitch_um[1]
    w = sampling_period_um(DEPTHS, pitch, optics.na, optics.immersion_index)
    voxels = adaptive_voxels(optics, DEPTHS, minimum=minimum, oversample=oversample)
    for s, wz in zip(voxels, w):
        assert minimum <= s <= N or s == N < minimum
        resolves = lambda n: pitch / n <= wz / oversample * (1 + 1e-9)  # noqa: E731  the voxel fits the period
        assert resolves(s) or s == N  # fine enough, unless capped at the pixels
        assert s == minimum or not resolves(s - 1)  # and no finer than needed
    assert voxels[DEPTHS.index(0.0)] == min(N, max(minimum, math.ceil(oversample)))  # the native plane: K = 1
    assert voxels[-1] == N or oversample < 1  # far from focus (K = 7.1 at 20 µm) the pixels are the limit


def test_lenslets_sampling_is_the_defocus_disc_over_the_pitch():
    optics = load_optics("small")
    pitch = optics.period[1] * optics.voxel_pitch_um[1]
    tan = math.tan(math.asin(optics.na / optics.immersion_index))
    for z, k in zip(DEPTHS, lenslets_sampling(optics, DEPTHS)):
        assert k == pytest.approx(max(1.0, 2 * abs(z) * tan / pitch), rel=1e-12)


@pytest.mark.parametrize("bad", [{"minimum": 0}, {"minimum": 2.5}, {"oversample": 0.0}, {"oversample": float("inf")}])
def test_bad_parameters_are_refused(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        adaptive_voxels(load_optics("small"), DEPTHS, **bad)
