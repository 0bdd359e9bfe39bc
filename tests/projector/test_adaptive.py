"""The depth-adaptive grid: groups of depths on their own voxels per lenslet, one exact projector and adjoint."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from lfdeconv import LightFieldProjector, transpose_psf
from lfdeconv.core.adjoint import autograd_adjoint, dot_test
from lfdeconv.core.voxel_grid import expand_to_pixels, voxel_grid
from lfdeconv.projector.adaptive import AdaptiveGridProjector, adaptive_projector, group_depths
from lfdeconv.projector.direct import back_project_direct, forward_project_direct
from lfdeconv.reconstruct import GradientReconstruction, RichardsonLucy
from lfdeconv.reconstruct.losses import poisson_nll

from tests.conftest import random_psf

# per group: (n_z_k, s_y, s_x, n_t, n_s); the depth indices of each group; the period; the image.
# s = N, s = 1, N/s whole and not, odd and even kernels and periods, interleaved and one-depth
# groups, images that are no whole number of lenslets and images smaller than a kernel.
CASES = [
    ([(1, 3, 3, 11, 9), (2, 7, 7, 13, 13), (1, 1, 1, 5, 6)], [[1], [0, 3], [2]], (7, 7), (23, 19)),
    ([(2, 4, 3, 10, 16), (1, 8, 6, 9, 9)], [[0, 1], [2]], (8, 6), (17, 24)),
    ([(1, 2, 2, 25, 21), (1, 5, 5, 7, 8), (1, 3, 3, 9, 9)], [[2], [0], [1]], (5, 5), (12, 10)),
    ([(1, 2, 3, 15, 15)], [[0]], (5, 6), (11, 13)),  # one group on a coarse grid
]


def _projector(shapes, depths, period, gen, dtype=torch.float64, **terms):
    psfs = [random_psf(s, gen, dtype) for s in shapes]
    return adaptive_projector(psfs, depths, period, **terms), psfs


def _terms(image, gen, dtype=torch.float64):
    return {"background": 0.5 + torch.rand(image, generator=gen, dtype=dtype),
            "gain": 0.5 + torch.rand(image, generator=gen, dtype=dtype)}


def test_group_depths_partitions_the_depths_by_their_voxels():
    assert group_depths([3, 3, 5, (5, 5), 3, (2, 4)]) == [((3, 3), [0, 1, 4]), ((5, 5), [2, 3]), ((2, 4), [5])]


@pytest.mark.parametrize("shapes,depths,period,image", CASES)
def test_projector_matches_the_loop_definition(shapes, depths, period, image, gen):
    terms = _terms(image, gen)
    P, psfs = _projector(shapes, depths, period, gen, **terms)
    g = torch.rand(P.volume_shape(image), generator=gen, dtype=torch.float64)
    parts = P.unpack(g, image)
    grids = [voxel_grid(period, s[1:3]) for s in shapes]
    f = sum(forward_project_direct(v, H, grid=grid, image_shape=image) for v, H, grid in zip(parts, psfs, grids))
    torch.testing.assert_close(P(g, image), f * terms["gain"] + terms["background"], rtol=1e-12, atol=1e-12)
    y = torch.rand(image, generator=gen, dtype=torch.float64)
    back = [back_project_direct(y * terms["gain"], transpose_psf(H, lenslet_period=period), grid=grid,
                                volume_shape=v.shape[-2:]) for v, H, grid in zip(parts, psfs, grids)]
    torch.testing.assert_close(P.back_project(y), P.pack(back), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("shapes,depths,period,image", CASES)
def test_back_projection_is_autograds_vjp(shapes, depths, period, image, gen):
    P, _ = _projector(shapes, depths, period, gen, **_terms(image, gen))
    g = torch.rand((2, *P.volume_shape(image)), generator=gen, dtype=torch.float64)
    y = torch.randn((2, *image), generator=gen, dtype=torch.float64)
    vjp = autograd_adjoint(lambda v: P.forward_project(v, image), g, y)
    torch.testing.assert_close(P.back_project(y), vjp, rtol=1e-12, atol=1e-12)
    g.requires_grad_(True)
    (grad,) = torch.autograd.grad((P.forward_project(g, image) * y).sum(), g)
    torch.testing.assert_close(grad, P.back_project(y), rtol=1e-12, atol=1e-12)


def test_gradcheck_of_the_forward_projection(gen):
    P, _ = _projector([(1, 2, 2, 5, 5), (1, 3, 3, 3, 4)], [[1], [0]], (3, 3), gen, gain=torch.rand(5, 4, generator=gen,
                                                                                                       dtype=torch.float64))
    g = torch.rand(P.volume_shape((5, 4)), generator=gen, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: P.forward_project(v, (5, 4)), (g,))


@pytest.mark.parametrize("dtype,bar", [(torch.float64, 1e-14), (torch.float32, 1e-6)])
@pytest.mark.parametrize("shapes,depths,period,image", CASES)
def test_dot_test(shapes, depths, period, image, dtype, bar):
    for seed in range(3):
        gen = torch.Generator().manual_seed(seed)
        P, _ = _projector(shapes, depths, period, gen, dtype, gain=0.5 + torch.rand(image, generator=gen, dtype=dtype))
        n = P.volume_shape(image)
        for x, y in [(torch.randn(n, generator=gen, dtype=dtype), torch.randn(image, generator=gen, dtype=dtype)),
                     (torch.rand(n, generator=gen, dtype=dtype), torch.rand(image, generator=gen, dtype=dtype))]:
            assert dot_test(lambda v: P.forward_project(v, image), P.back_project, x, y) < bar


def test_dot_test_catches_a_group_projected_on_the_wrong_grid(gen):
    P, psfs = _projector(*CASES[0][:3], gen)
    image = CASES[0][3]
    wrong = LightFieldProjector(psfs[0])  # group 0's 3 x 3 classes taken as a 3-pixel lenslet
    x = torch.rand(P.volume_shape(image), generator=gen, dtype=torch.float64)
    y = torch.rand(image, generator=gen, dtype=torch.float64)

    def back(f):
        parts = list(P.unpack(P.back_project(f), image))
        parts[0] = wrong.back_project(f)[:, :parts[0].shape[-2], :parts[0].shape[-1]]
        return P.pack(parts)

    assert dot_test(lambda v: P.forward_project(v, image), back, x, y) > 1e-3


@pytest.mark.parametrize("s", [1, 3, 7])
def test_one_group_is_the_plain_projector_bit_for_bit(s, gen):
    H = random_psf((3, s, s, 11, 9), gen)
    image = (23, 19)
    terms = _terms(image, gen)
    plain = LightFieldProjector(H, lenslet_period=(7, 7), **terms)
    P = AdaptiveGridProjector([LightFieldProjector(H, lenslet_period=(7, 7))], **terms)
    g = torch.rand((2, *plain.volume_shape(image)), generator=gen, dtype=torch.float64)
    y = torch.rand((2, *image), generator=gen, dtype=torch.float64)
    assert torch.equal(P(g.flatten(-3), image), plain(g, image))
    assert torch.equal(P.back_project(y), plain.back_project(y).flatten(-3))
    assert torch.equal(P.to_stack(g.flatten(-3), image), g)
    assert torch.equal(P.sensitivity(image), plain.sensitivity(image).flatten())


def test_one_group_reconstructs_as_the_plain_projector_bit_for_bit(gen):
    H = random_psf((2, 3, 3, 11, 11), gen, torch.float32)
    plain = LightFieldProjector(H, lenslet_period=(7, 7), background=2.0)
    P = AdaptiveGridProjector([LightFieldProjector(H, lenslet_period=(7, 7))], background=2.0)
    image = torch.poisson(plain(torch.rand(plain.volume_shape((21, 21)), generator=gen) * 50, (21, 21)), generator=gen)
    a, b = RichardsonLucy(plain, max_iter=5).reconstruct(image), RichardsonLucy(P, max_iter=5).reconstruct(image)
    assert torch.equal(b.volume, a.volume.flatten()) and a.history.nll == b.history.nll


def test_pack_unpack_and_shapes(gen):
    P, _ = _projector(*CASES[0][:3], gen)
    image = CASES[0][3]
    assert P.layout(image) == [(1, 10, 8), (2, 23, 19), (1, 3, 3)]  # anchors 1, 3, 5 (s = 3) and 3 (s = 1) of 7
    assert P.volume_shape(image) == (80 + 2 * 23 * 19 + 9,)
    assert P.voxels_per_lenslet == [(7, 7), (3, 3), (1, 1), (7, 7)]
    g = torch.rand((2, *P.volume_shape(image)), generator=gen, dtype=torch.float64)
    assert torch.equal(P.pack(P.unpack(g, image)), g)
    with pytest.raises(ValueError, match="pass image_shape"):
        P.forward_project(g)
    P.back_project(torch.ones(image, dtype=torch.float64))  # the image size is then known
    assert P.forward_project(g).shape == (2, *image)
    with pytest.raises(ValueError, match="packed volume for an image"):
        P.forward_project(g[:, 1:], image)


def test_projectors_with_their_own_background_or_mismatched_depths_are_refused(gen):
    H = random_psf((1, 3, 3, 5, 5), gen)
    with pytest.raises(ValueError, match="own background or gain"):
        AdaptiveGridProjector([LightFieldProjector(H, lenslet_period=(7, 7), background=1.0)])
    with pytest.raises(ValueError, match="exactly one group"):
        AdaptiveGridProjector([LightFieldProjector(H, lenslet_period=(7, 7))] * 2, [[0], [0]])
    with pytest.raises(ValueError, match="share one sensor"):
        AdaptiveGridProjector([LightFieldProjector(H, lenslet_period=(7, 7)), LightFieldProjector(H, lenslet_period=(6, 6))])


def test_to_stack_on_the_pixel_grid_is_expand_to_pixels(gen):
    P, _ = _projector(*CASES[0][:3], gen)
    image = CASES[0][3]
    g = torch.rand(P.volume_shape(image), generator=gen, dtype=torch.float64)
    stack = P.to_stack(g, image)
    assert stack.shape == (4, *image)  # the finest group is on the pixels (s = N = 7)
    for part, group, shape in zip(P.unpack(g, image), P.depths, CASES[0][0]):
        torch.testing.assert_close(stack[list(group)], expand_to_pixels(part, voxel_grid((7, 7), shape[1:3]), image),
                                   rtol=0, atol=1e-15)


def test_to_stack_keeps_each_coarse_voxels_light_where_s_divides_the_finest(gen):
    P, _ = _projector([(1, 2, 2, 5, 5), (1, 4, 4, 5, 5), (1, 1, 1, 5, 5)], [[0], [1], [2]], (8, 8), gen)
    image = (32, 24)
    g = torch.rand((2, *P.volume_shape(image)), generator=gen, dtype=torch.float64)
    stack = P.to_stack(g, image)
    assert stack.shape == (2, 3, 16, 12)
    for z, part in enumerate(P.unpack(g, image)):
        torch.testing.assert_close(stack[:, z].sum((-2, -1)), part[:, 0].sum((-2, -1)), rtol=1e-13, atol=0)
    torch.testing.assert_close(P.from_stack(stack, image), g, rtol=1e-13, atol=0)  # binning undoes it


def test_from_stack_is_the_transpose_of_the_replication(gen):
    P, _ = _projector(*CASES[2][:3], gen)
    image = CASES[2][3]
    fine = P.finest_grid
    ratios = torch.cat([torch.full((int(np.prod(s)),), p.voxels_per_lenslet[0] * p.voxels_per_lenslet[1]
                                   / (fine.voxels[0] * fine.voxels[1]), dtype=torch.float64)
                        for p, s in zip(P.projectors, P.layout(image))])
    x = torch.rand(P.volume_shape(image), generator=gen, dtype=torch.float64)
    y = torch.rand((P.n_z, *fine.volume_shape(image)), generator=gen, dtype=torch.float64)
    assert dot_test(lambda v: P.to_stack(v / ratios, image), lambda s: P.from_stack(s, image), x, y) < 1e-14


def test_richardson_lucy_converges_on_a_small_phantom(gen):
    psfs = [random_psf((2, 2, 2, 15, 15), gen, torch.float32), random_psf((1, 6, 6, 15, 15), gen, torch.float32)]
    P = adaptive_projector(psfs, [[0, 2], [1]], (6, 6), background=1.0)
    image_shape = (30, 30)
    truth = P.from_stack(torch.zeros(3, 30, 30).index_fill_(-1, torch.tensor([7, 8, 20]), 40.0), image_shape)
    image = P(truth, image_shape)  # noiseless: RL's NLL falls towards that of the truth
    volume, hist = RichardsonLucy(P, max_iter=80).reconstruct(image)
    assert volume.shape == P.volume_shape(image_shape)
    assert all(b <= a * (1 + 1e-6) for a, b in zip(hist.nll, hist.nll[1:]))
    best = float(poisson_nll(image.double(), image.double()))  # the NLL of the truth (a perfect fit)
    assert hist.final_nll - best < 0.02 * (hist.nll[0] - best)
    batch = RichardsonLucy(P, max_iter=3, accelerate=True)(torch.stack([image, 2 * image]))
    assert batch.shape == (2, *P.volume_shape(image_shape))


def test_richardson_lucy_refuses_the_antialias_filter(gen):
    P, _ = _projector(*CASES[1][:3], gen, dtype=torch.float32)
    with pytest.raises(ValueError, match="one lateral grid"):
        RichardsonLucy(P, antialias=True, antialias_widths=[2.0, 2.0, 2.0])


def test_gradient_reconstruction_on_an_adaptive_grid(gen):
    P, _ = _projector(*CASES[1][:3], gen, background=0.5)
    image_shape = CASES[1][3]
    truth = torch.rand(P.volume_shape(image_shape), generator=gen, dtype=torch.float64) * 20
    image = torch.poisson(P(truth, image_shape), generator=gen)
    model = GradientReconstruction(P, image)
    hist = model.fit(30, "adam", lr=0.05)
    assert model.volume().shape == P.volume_shape(image_shape)
    assert hist.final_loss < hist.loss[0]
