"""Richardson–Lucy with total variation (one-step-late, Dey et al. 2006)."""
from __future__ import annotations

import pytest
import torch

from lfdeconv import LightFieldProjector
from lfdeconv.reconstruct import RichardsonLucy
from lfdeconv.reconstruct.penalties import penalty_gradient, penalty_value
from lfdeconv.reconstruct.rl_tv import RichardsonLucyTV, TVPenalty

from tests.conftest import random_psf


def problem(gen, dtype=torch.float64, background=0.5, photons=50.0):
    H = random_psf((3, 3, 3, 9, 9), gen, dtype)
    P = LightFieldProjector(H, background=background)
    truth = torch.rand((3, 15, 15), generator=gen, dtype=dtype)
    f = torch.poisson(P(truth).double() * photons, generator=gen).to(dtype)
    return P, f


@pytest.mark.parametrize("accelerate", [False, True])
def test_strength_zero_is_plain_rl_bit_for_bit(accelerate, gen):
    P, f = problem(gen, background=None)
    plain = RichardsonLucy(P, max_iter=15, accelerate=accelerate)(f)
    tv = RichardsonLucyTV(P, strength=0.0, max_iter=15, accelerate=accelerate)(f)
    assert torch.equal(plain, tv)


def test_one_iteration_matches_the_formula(gen):
    """g1 = g0 · Hᵀ(f / (H g0 + b)) / max(Hᵀ1 + λ ∇TV_ε(g0), 0.1 Hᵀ1), λ = strength · mean Hᵀ1, ε = 1e-3 · mean g0."""
    P, f = problem(gen)
    strength, wl, wa = 0.2, 1.0, 0.5
    g1 = RichardsonLucyTV(P, strength=strength, lateral_weight=wl, axial_weight=wa, max_iter=1)(f)
    sens = P.sensitivity(f.shape)
    g0 = torch.full_like(sens, float((f.sum() - 0.5 * f.numel()) / sens.sum()))
    lam = strength * float(sens.mean())
    grad = penalty_gradient("tv", g0, 1e-3 * float(g0.mean()), wl, wa)[0]
    denominator = torch.maximum(sens + lam * grad, 0.1 * sens)
    expected = g0 * P.back_project(f / P(g0)) / denominator
    assert torch.allclose(g1, expected, rtol=1e-12, atol=0)


def test_tv_term_is_the_gradient_of_the_penalty_it_names(gen):
    """The denominator's term is ∂/∂g of Σ √(|W∇g|² + ε²): autograd agrees."""
    g = torch.rand(1, 3, 6, 6, generator=gen, dtype=torch.float64, requires_grad=True)
    (auto,) = torch.autograd.grad(penalty_value("tv", g, 1.0, 0.3, smoothing=0.01).sum(), g)
    assert torch.allclose(penalty_gradient("tv", g.detach(), 0.01, 1.0, 0.3), auto, rtol=1e-12, atol=1e-14)


def test_denominator_is_kept_above_a_fraction_of_the_sensitivity(gen):
    P, f = problem(gen)
    rl = RichardsonLucyTV(P, strength=50.0, max_iter=40)
    volume = rl(f)
    clamped = rl.history.penalty["clamped_voxels"]
    assert len(clamped) == 40 and max(clamped) > 0
    assert bool(torch.isfinite(volume).all()) and bool((volume >= 0).all())
    sens = P.sensitivity(f.shape)
    penalty = TVPenalty(50.0)
    inverse = penalty.inverse_denominator(volume[None], sens, sens > 0)
    assert bool((inverse <= 1 / (0.1 * sens) * (1 + 1e-12)).all())


def test_tv_lowers_the_estimates_total_variation(gen):
    """Within the strengths one-step-late updates suit (above about 0.005 here they oscillate)."""
    P, f = problem(gen)
    values = [float(penalty_value("tv", RichardsonLucyTV(P, strength=s, max_iter=50)(f))) for s in (0.0, 0.0003, 0.001, 0.003)]
    assert values[0] > values[1] > values[2] > values[3]
    assert values[0] == float(penalty_value("tv", RichardsonLucy(P, max_iter=50)(f)))


def test_scaling_the_data_scales_the_volume(gen):
    P, f = problem(gen, background=None)
    a = RichardsonLucyTV(P, strength=0.05, axial_weight=0.5, max_iter=20)(f)
    b = RichardsonLucyTV(P, strength=0.05, axial_weight=0.5, max_iter=20)(f * 1024.0)
    assert torch.allclose(b, a * 1024.0, rtol=1e-9, atol=0)


def test_batched_equals_one_by_one(gen):
    P, f = problem(gen)
    f2 = torch.poisson(f * 3.0, generator=gen)
    both = RichardsonLucyTV(P, strength=0.05, max_iter=10)(torch.stack([f, f2]))
    for image, volume in zip((f, f2), both):
        assert torch.allclose(volume, RichardsonLucyTV(P, strength=0.05, max_iter=10)(image), rtol=1e-12, atol=0)


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="strength"):
        TVPenalty(-1.0)
    with pytest.raises(ValueError, match="smoothing"):
        TVPenalty(0.1, smoothing=0.0)
    with pytest.raises(ValueError, match="min_denominator"):
        TVPenalty(0.1, min_denominator=0.0)
