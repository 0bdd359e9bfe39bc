"""UnrolledRL and DirectUNet: shapes, RL at initialisation, gradients through the exact operator to every weight."""
from __future__ import annotations

import pytest
import torch

from lfdeconv import LightFieldProjector
from lfdeconv.config.schema import ConfigError
from lfdeconv.reconstruct.learned.dataset import SceneDataset
from lfdeconv.reconstruct.learned.models import DirectUNet, UnrolledRL, build_model
from lfdeconv.reconstruct.learned.training import nrmse_loss
from lfdeconv.reconstruct.richardson_lucy import RichardsonLucy
from tests.reconstruct.learned.conftest import IMAGE, smooth_psf

MODELS = [lambda P: UnrolledRL(P, steps=2, channels=3), lambda P: UnrolledRL(P, steps=3, shared=True, channels=2, layers=1, final_levels=0),
          lambda P: UnrolledRL(P, steps=2, channels=2, conv="3d", final_levels=0), lambda P: UnrolledRL(P, steps=2, channels=2, lenslet_phase=False, final_levels=1),
          lambda P: DirectUNet(P, channels=2, levels=2), lambda P: DirectUNet(P, channels=2, levels=0)]


def _batch(P, n=2, seed=0):
    samples = [SceneDataset(P, IMAGE, seed=seed).sample(i) for i in range(n)]
    return tuple(torch.stack(t) for t in zip(*samples))


def _randomise(model, seed=0):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(0.2 * torch.randn(p.shape, generator=g, dtype=p.dtype))
    return model


@pytest.mark.parametrize("make", MODELS)
def test_shapes_config_and_rebuild(make, projector):
    model = _randomise(make(projector))
    image, truth, background = _batch(projector)
    out = model(image, background)
    assert out.shape == truth.shape and out.dtype == torch.float64 and bool((out >= 0).all())
    assert torch.allclose(model(image[0], background[0]), out[0], rtol=1e-12)
    rebuilt = build_model(model.config, projector)
    rebuilt.load_state_dict(model.state_dict())
    assert torch.equal(rebuilt(image, background), out)


def test_untrained_unrolled_network_is_richardson_lucy(projector):
    image, _, _ = _batch(projector, 1)
    P = LightFieldProjector(projector.H, background=2.0)
    net = UnrolledRL(P, steps=3)
    rl = RichardsonLucy(P, max_iter=3)(image[0])
    assert torch.allclose(net(image[0]), rl, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("make", MODELS)
def test_gradients_reach_every_weight_through_the_projector(make, projector):
    model = _randomise(make(projector))
    image, truth, background = _batch(projector)
    loss = nrmse_loss(model(image, background), truth)
    params = dict(model.named_parameters())
    grads = torch.autograd.grad(loss, list(params.values()))
    for (name, p), g in zip(params.items(), grads):
        assert g is not None and bool(torch.isfinite(g).all()) and float(g.abs().max()) > 0, name
    # the gradient is the derivative (central differences along a random direction, float64), so the
    # backward pass through forward_project/back_project (the exact Hᵀ and H) is right
    gen = torch.Generator().manual_seed(1)
    direction = [torch.randn(p.shape, generator=gen, dtype=p.dtype) for p in params.values()]
    predicted = sum(float((g * d).sum()) for g, d in zip(grads, direction))
    eps = 1e-6

    def loss_at(t: float) -> float:
        with torch.no_grad():
            for p, d in zip(params.values(), direction):
                p.add_(t * d)
            value = float(nrmse_loss(model(image, background), truth))
            for p, d in zip(params.values(), direction):
                p.sub_(t * d)
        return value

    numeric = (loss_at(eps) - loss_at(-eps)) / (2 * eps)
    assert numeric == pytest.approx(predicted, rel=1e-4, abs=1e-9)


def test_image_gradient_is_the_back_projection_of_the_first_step(projector):
    """d(Σ w·x₁)/d f for one RL step goes through Hᵀ: equal to the hand-derived chain through the operator."""
    net = UnrolledRL(projector, steps=1)  # zero corrections, α = 1: x₁ = x₀ · Aᵀ(f / (A x₀ + b)) / Aᵀ1
    image, _, background = _batch(projector, 1)
    f = image[0].clone().requires_grad_(True)
    b = float(background[0])
    x1 = net(f, b)
    w = torch.rand(x1.shape, generator=torch.Generator().manual_seed(3), dtype=x1.dtype)
    (grad,) = torch.autograd.grad((w * x1).sum(), f)
    s = projector.sensitivity(IMAGE)
    x0 = ((f.detach() - b).sum().clamp_min(0) / s.sum()) * torch.ones_like(s)
    expected = projector.forward_project(x0) + b
    # x₁ depends on f through the mean flux (x₀ ∝ Σ(f − b)) and through the ratio f / (A x₀ + b)
    with torch.no_grad():
        direct = projector.forward_project(w * x0 / s) / expected
    flux_part = grad - direct
    assert torch.allclose(flux_part, flux_part.flatten()[0].expand_as(flux_part), rtol=1e-9, atol=1e-12)


def test_build_model_names_a_bad_key(projector):
    with pytest.raises(ConfigError, match="model.kind"):
        build_model({"kind": "transformer"}, projector)
    with pytest.raises(ConfigError, match="model"):
        build_model({"kind": "unrolled", "stepz": 3}, projector)
    with pytest.raises(ValueError, match="detached"):
        UnrolledRL(LightFieldProjector(smooth_psf().requires_grad_(True)))
