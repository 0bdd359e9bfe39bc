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


# regeneration: odd and even kernels, non-square classes, 1 depth, 1 x 1 classes, a coarser voxel grid
REGEN = [((3, 5, 5, 13, 13), None), ((2, 4, 3, 10, 7), None), ((1, 1, 1, 5, 4), None), ((1, 7, 7, 31, 31), None),
         ((2, 3, 3, 11, 11), (5, 5)), ((2, 3, 2, 12, 9), (5, 4))]


@pytest.mark.parametrize("shape,period", REGEN)
def test_shared_weights_regenerate_h_ht_and_the_state_dict_exactly(shape, period, gen):
    both, shared = _pair(shape, period, gen)
    assert torch.equal(shared.H, both.H) and shared.H.dtype == both.H.dtype
    assert torch.equal(shared.transpose_psf(), both.transpose_psf())
    assert torch.equal(shared.psf_from_weights(), both.H)
    a, b = shared.state_dict(), both.state_dict()
    assert list(a) == list(b) and all(torch.equal(a[k], b[k]) for k in b)
    # the projections: the same forward weight, and the adjoint of its GEMMs against the exact Ht's weight
    image = (17, 23)
    v = torch.rand(2, *both.volume_shape(image), generator=gen, dtype=torch.float64)
    f = torch.rand(2, *image, generator=gen, dtype=torch.float64)
    assert torch.equal(shared.forward_project(v, image), both.forward_project(v, image))
    ref = both.back_project(f)
    assert float((shared.back_project(f) - ref).abs().max()) <= 1e-12 * float(ref.abs().max())


@pytest.mark.parametrize("shape,period", REGEN)
def test_shared_weights_dot_test_and_autograd(shape, period, gen):
    from lfdeconv.core.adjoint import autograd_adjoint, dot_test

    _, shared = _pair(shape, period, gen)
    image = (9, 14)
    v = torch.randn(*shared.volume_shape(image), generator=gen, dtype=torch.float64)
    f = torch.randn(*image, generator=gen, dtype=torch.float64)
    forward = lambda x: shared.forward_project(x, image)  # noqa: E731
    assert dot_test(forward, shared.back_project, v, f) < 1e-14
    vjp = autograd_adjoint(forward, v, f)
    ref = shared.back_project(f)
    assert float((vjp - ref).abs().max()) <= 1e-13 * float(ref.abs().max())
    small = torch.rand(*shared.volume_shape((4, 5)), generator=gen, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: shared.forward_project(x, (4, 5)), (small,))


def test_state_dicts_load_across_the_weight_modes(gen):
    shape, period = (2, 3, 3, 11, 11), (5, 5)
    H1, H2 = (torch.rand(shape, generator=gen, dtype=torch.float64) for _ in range(2))
    both2 = lfdeconv.LightFieldProjector(H2, lenslet_period=period, background=0.5)
    shared = lfdeconv.LightFieldProjector(H1, lenslet_period=period, weights="shared", background=0.1)
    shared.load_state_dict(both2.state_dict())  # "both" → "shared": the weight is rebuilt from H
    assert torch.equal(shared.H, H2) and torch.equal(shared.weight_forward, both2.weight_forward)
    assert shared.plan == lfdeconv.LightFieldProjector(H2, lenslet_period=period, weights="shared").plan
    assert float(shared.background) == 0.5 and "H" not in dict(shared.named_buffers())
    both1 = lfdeconv.LightFieldProjector(H1.clone(), lenslet_period=period, background=0.1)
    both1.load_state_dict(shared.state_dict())  # "shared" → "both"
    assert torch.equal(both1.H, H2) and torch.equal(both1.weight_back, both2.weight_back)
    with pytest.raises(RuntimeError, match="Missing key.*H"):
        shared.load_state_dict({"background": torch.tensor(0.5, dtype=torch.float64)})
    wrong = lfdeconv.LightFieldProjector(torch.rand(2, 3, 3, 9, 9, dtype=torch.float64), lenslet_period=period,
                                         background=0.1)
    with pytest.raises(RuntimeError, match="size mismatch for H"):
        shared.load_state_dict(wrong.state_dict())
    negative = both2.state_dict()
    negative["H"] = -negative["H"]
    with pytest.raises(ValueError, match="negative"):
        shared.load_state_dict(negative)
    assert torch.equal(shared.H, H2)  # a refused load leaves the projector as it was


def test_shared_weights_move_dtype_and_flush_subnormals(gen):
    H = torch.rand(2, 3, 3, 9, 9, generator=gen, dtype=torch.float64)
    H[0, 1, 1, 4, 4] = 1e-310  # subnormal in float64
    shared = lfdeconv.LightFieldProjector(H, weights="shared")
    both = lfdeconv.LightFieldProjector(H)
    assert shared.flushed_subnormals == 1 and both.flushed_subnormals == 2  # both weights of "both" hold it
    flushed = H.clone()
    flushed[0, 1, 1, 4, 4] = 0
    assert torch.equal(shared.H, flushed)  # the PSF the projector uses
    f32 = lfdeconv.LightFieldProjector(H, weights="shared").to(torch.float32)
    assert f32.dtype == torch.float32 and torch.equal(f32.H, flushed.float())
    assert f32.state_dict()["H"].dtype == torch.float32 and f32.nbytes * 2 == shared.nbytes


def test_psf_from_forward_weight_torch_path_matches(gen):
    from lfdeconv.core.voxel_grid import voxel_grid
    from lfdeconv.projector.weights import polyphase_weight, psf_from_forward_weight

    H = torch.rand(3, 3, 2, 12, 9, generator=gen).to(torch.bfloat16)  # no compiled gather for bfloat16
    grid = voxel_grid((5, 4), (3, 2))
    w = polyphase_weight(H, True, grid, depth_order=(2, 0, 1))
    assert torch.equal(psf_from_forward_weight(w, (12, 9), grid, (2, 0, 1)), H)


def test_rl_with_shared_weights_reuses_its_sensitivity(gen, monkeypatch):
    _, shared = _pair((2, 3, 3, 9, 9), None, gen)
    image = shared.forward_project(torch.rand(2, 12, 12, generator=gen, dtype=torch.float64)) + 0.1
    rl = RichardsonLucy(shared, max_iter=2)
    calls = []
    real = shared.sensitivity
    monkeypatch.setattr(shared, "sensitivity", lambda shape: calls.append(shape) or real(shape))
    first = rl(image)
    assert torch.equal(rl(image), first) and len(calls) == 1  # H regenerated per access is no cache key
