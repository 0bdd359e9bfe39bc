"""LightFieldProjector(weights="shared"): one cached weight used both ways, the exact adjoint."""
from __future__ import annotations

import pytest
import torch

import lfdeconv
from lfdeconv.reconstruct import RichardsonLucy

# (H shape, image shape, lenslet period or None): odd and even kernels, non-square classes, a kernel
# larger than the image, a 1 x 1 image, and a coarser voxel grid (3 voxels per 5-pixel lenslet)
CASES = [((3, 5, 5, 13, 13), (17, 23), None), ((2, 4, 3, 10, 7), (9, 11), None), ((2, 3, 3, 7, 7), (1, 1), None),
         ((1, 7, 7, 31, 31), (12, 20), None), ((2, 3, 3, 11, 11), (15, 20), (5, 5))]


def _pair(shape, period, gen):
    H = torch.rand(shape, generator=gen, dtype=torch.float64)
    both = lfdeconv.LightFieldProjector(H, lenslet_period=period)
    return both, lfdeconv.LightFieldProjector(H, lenslet_period=period, weights="shared")


@pytest.mark.parametrize("shape,image,period", CASES)
def test_shared_weights_back_project_as_the_exact_ht(shape, image, period, gen):
    both, shared = _pair(shape, period, gen)
    f = torch.rand(2, *image, generator=gen, dtype=torch.float64)
    ref = both.back_project(f, apply_gain=False)
    out = shared.back_project(f, apply_gain=False)
    assert out.shape == ref.shape
    assert float((out - ref).abs().max()) <= 1e-13 * float(ref.abs().max())
    # the mission's check: autograd's VJP of the plain polyphase forward (conv2d form) is the back projection
    g = torch.zeros(2, *both.volume_shape(image), dtype=torch.float64, requires_grad=True)
    lfdeconv.projector.functional.forward_project(g, shared.weight_forward, shared.grid.voxels, shared.shape.kernel,
                                        grid=None if shared.grid.native else shared.grid,
                                        image_shape=image).backward(f)
    assert float((g.grad - out).abs().max()) <= 1e-13 * float(out.abs().max())
    # the normalized dot test
    v = torch.randn(2, *both.volume_shape(image), generator=gen, dtype=torch.float64)
    Pg, Bf = shared.forward_project(v, image, apply_gain=False), out
    lhs, rhs = float((Pg * f).sum()), float((v * Bf).sum())
    assert abs(lhs - rhs) <= 1e-14 * (float(Pg.norm() * f.norm()) + float(v.norm() * Bf.norm()))


def test_shared_weights_hold_the_forward_weight_alone_and_reconstruct_the_same(gen):
    both, shared = _pair((3, 5, 5, 13, 13), None, gen)
    assert shared.weight_back is None and not shared.holds_psf and "H" not in dict(shared.named_buffers())
    w = both.weight_forward.numel() * both.weight_forward.element_size()
    assert both.weight_back.numel() * both.weight_back.element_size() == w
    assert shared.nbytes == w and both.nbytes == w + w + both.H.numel() * both.H.element_size()
    image = both.forward_project(torch.rand(3, 20, 25, generator=gen, dtype=torch.float64), apply_gain=False) + 0.5
    a = RichardsonLucy(both, max_iter=10)(image)
    b = RichardsonLucy(shared, max_iter=10)(image)
    torch.testing.assert_close(b, a, rtol=1e-12, atol=0)
    f32 = shared.to(torch.float32)  # a move keeps the mode
    assert f32.weight_back is None and f32.back_project(image.float(), apply_gain=False).dtype == torch.float32


def test_weights_mode_errors():
    H = torch.rand(2, 3, 3, 7, 7)
    with pytest.raises(ValueError, match="'both' or 'shared'"):
        lfdeconv.LightFieldProjector(H, weights="half")
    with pytest.raises(ValueError, match="transpose_mode='exact'"):
        lfdeconv.LightFieldProjector(H, weights="shared", transpose_mode="prevedel")


@pytest.mark.parametrize("period", [None, (5, 5)])
def test_shared_weights_are_one_autograd_pair_that_saves_nothing(period, gen):
    """With shared weights too, the VJP of project is the (shared) back projection and vice versa,
    and a gradient step keeps no activations (plain autograd through the tap loop kept 25 tensors)."""
    shape = (2, 3, 3, 11, 11)
    both, shared = _pair(shape, period, gen)
    image = (15, 20)
    g = torch.rand(2, *both.volume_shape(image), generator=gen, dtype=torch.float64, requires_grad=True)
    f = torch.rand(2, *image, generator=gen, dtype=torch.float64, requires_grad=True)
    saved = []
    with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(t.shape) or t, lambda t: t):
        loss = shared.forward_project(g, image, apply_gain=False).sum() + shared.back_project(f, apply_gain=False).sum()
    assert saved == []
    loss.backward()
    ones_f, ones_g = torch.ones_like(f), torch.ones_like(g)
    assert torch.equal(g.grad, shared.back_project(ones_f, apply_gain=False))
    assert torch.equal(f.grad, shared.forward_project(ones_g, image, apply_gain=False))
    ref = both.back_project(ones_f, apply_gain=False)
    assert float((g.grad - ref).abs().max()) <= 1e-13 * float(ref.abs().max())
