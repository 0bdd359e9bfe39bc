"""The projector's build without Ht: one support pass over H, both weights gathered straight from H."""
from __future__ import annotations

import pytest
import torch

import lfdeconv
from lfdeconv.core.voxel_grid import voxel_grid
from lfdeconv.projector.plan import depth_plan, psf_support
from lfdeconv.projector.weights import polyphase_back_weight, polyphase_weight

# odd and even kernels, non-square classes, 1 depth, 1 x 1 classes, coarser voxel grids
SHAPES = [((4, 5, 5, 23, 23), None), ((3, 4, 3, 20, 17), None), ((1, 1, 1, 5, 4), None),
          ((3, 3, 3, 21, 21), (5, 5)), ((3, 3, 2, 22, 19), (7, 5)), ((2, 2, 2, 9, 9), (3, 4))]


def _sparse_psf(shape, gen, dtype):
    """A PSF whose depths reach different radii, so that the plan sorts and skips."""
    H = torch.rand(shape, generator=gen, dtype=dtype)
    n_z, n_t, n_s = shape[0], shape[3], shape[4]
    for z in range(n_z):
        r = 1 + (3 * z) % max(1, n_t // 2)
        mask = torch.zeros(n_t, n_s, dtype=dtype)
        mask[max(0, n_t // 2 - r): n_t // 2 + r + 1, max(0, n_s // 2 - r): n_s // 2 + r + 1] = 1
        H[z] *= mask
    return H


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape,period", SHAPES)
def test_support_pass_gives_the_plan_of_h_and_its_transpose(shape, period, dtype, gen):
    H = _sparse_psf(shape, gen, dtype)
    H.view(-1)[0] = 1e-40 if dtype == torch.float32 else 1e-310  # one subnormal
    grid = voxel_grid(period or shape[1:3], shape[1:3])
    Ht = lfdeconv.transpose_psf(H, lenslet_period=grid.period)
    for flush in (0.0, float(torch.finfo(dtype).tiny)):
        support = psf_support(H, grid, flush_below=flush)
        assert support.subnormals == 1
        assert depth_plan(H, grid, support=support) == depth_plan(H, grid, Ht, flush_below=flush)
        assert depth_plan(H, grid, support=support._replace(back=None)) == depth_plan(H, grid, flush_below=flush)


@pytest.mark.parametrize("shape,period", SHAPES)
def test_back_weight_straight_from_h_is_that_of_ht(shape, period, gen):
    H = _sparse_psf(shape, gen, torch.float64)
    grid = voxel_grid(period or shape[1:3], shape[1:3])
    order = tuple(reversed(range(shape[0])))
    ref = polyphase_weight(lfdeconv.transpose_psf(H, lenslet_period=grid.period), False, grid, order)
    out = polyphase_back_weight(H, grid, order)
    assert out.shape == ref.shape and out.stride() == ref.stride() and torch.equal(out, ref)
    # the torch path (a tensor that requires grad) gives the same values
    torch_path = polyphase_back_weight(H.clone().requires_grad_(), grid, order)
    assert torch.equal(torch_path.detach(), ref)
    # and the compiled forward weight is the torch gather's
    assert torch.equal(polyphase_weight(H, True, grid, order), polyphase_weight(H.clone().requires_grad_(), True, grid,
                                                                            order).detach())


@pytest.mark.parametrize("shape,period", SHAPES)
def test_built_projector_holds_the_weights_of_the_transpose_path(shape, period, gen):
    H = _sparse_psf(shape, gen, torch.float32)
    P = lfdeconv.LightFieldProjector(H, lenslet_period=period)
    grid = P.grid
    Ht = lfdeconv.transpose_psf(H, lenslet_period=grid.period)
    plan = depth_plan(H, grid, Ht, flush_below=float(torch.finfo(H.dtype).tiny))
    assert P.plan == plan and P.kernel_t == tuple(Ht.shape[3:])
    assert torch.equal(P.weight_forward, polyphase_weight(H, True, grid, plan.order))
    assert torch.equal(P.weight_back, polyphase_weight(Ht, False, grid, plan.order))


def test_psf_checks_keep_their_messages():
    H = torch.rand(2, 3, 3, 7, 7)
    for value, message in ((float("nan"), "non-finite"), (float("inf"), "non-finite"), (-1.0, "negative")):
        bad = H.clone()
        bad[1, 2, 2, 3, 3] = value
        with pytest.raises(ValueError, match=message):
            lfdeconv.LightFieldProjector(bad)
    with pytest.raises(ValueError, match="all zeros"):
        lfdeconv.LightFieldProjector(torch.zeros(2, 3, 3, 7, 7))
