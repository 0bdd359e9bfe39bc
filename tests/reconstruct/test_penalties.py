"""Difference operators, penalties and their proximal map, each against its definition."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lfdeconv.core.adjoint import autograd_adjoint, dot_test
from lfdeconv.reconstruct.penalties import (
    apply_adjoint,
    apply_operator,
    axis_weights,
    gradient,
    hessian,
    penalty_gradient,
    penalty_value,
    project_dual_ball,
    prox_nonnegative,
)
from lfdeconv.reconstruct.regularizers import total_variation

SHAPES = [(1, 4, 5), (3, 1, 1), (2, 3, 4), (4, 6, 2), (1, 1, 1)]
WEIGHTS = (0.7, 0.3)  # lateral, axial


def _forward_diff_np(g: np.ndarray, axis: int) -> np.ndarray:
    out = np.zeros_like(g)
    n = g.shape[axis]
    for i in range(n - 1):
        idx_hi = [slice(None)] * g.ndim
        idx_lo = [slice(None)] * g.ndim
        idx_hi[axis], idx_lo[axis] = i + 1, i
        out[tuple(idx_lo)] = g[tuple(idx_hi)] - g[tuple(idx_lo)]
    return out


def _hessian_np(g: np.ndarray, wl: float, wa: float) -> np.ndarray:
    """The Frobenius-norm components by their definition, on an unbatched (n_z, Y, X) volume."""
    w = {0: wa, 1: wl, 2: wl}
    comps = []
    for a, b in ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)):
        c = 1.0 if a == b else math.sqrt(2)
        comps.append(c * w[a] * w[b] * _forward_diff_np(_forward_diff_np(g, b), a))
    return np.stack(comps)


@pytest.mark.parametrize("shape", SHAPES)
def test_operators_match_loops(shape, rng):
    g = rng.normal(size=shape)
    wl, wa = WEIGHTS
    grad = gradient(torch.from_numpy(g), wl, wa)[0].numpy()
    expected = np.stack([wa * _forward_diff_np(g, 0), wl * _forward_diff_np(g, 1), wl * _forward_diff_np(g, 2)])
    assert np.allclose(grad, expected, rtol=0, atol=1e-14)
    assert np.allclose(hessian(torch.from_numpy(g), wl, wa)[0].numpy(), _hessian_np(g, wl, wa), rtol=0, atol=1e-13)


@pytest.mark.parametrize("kind", ["tv", "hessian"])
@pytest.mark.parametrize("shape", SHAPES)
def test_adjoints_by_dot_test_and_autograd(kind, shape, gen):
    wl, wa = WEIGHTS
    x = torch.randn((2,) + shape, generator=gen, dtype=torch.float64)
    y = torch.randn((2, 3 if kind == "tv" else 6) + shape, generator=gen, dtype=torch.float64)
    forward = lambda v: apply_operator(kind, v, wl, wa)  # noqa: E731
    adjoint = lambda p: apply_adjoint(kind, p, wl, wa)  # noqa: E731
    assert dot_test(forward, adjoint, x, y) < 1e-14
    assert torch.allclose(adjoint(y), autograd_adjoint(forward, x, y), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("smoothing", [0.0, 0.05])
def test_tv_penalty_is_the_isotropic_total_variation(smoothing, gen):
    g = torch.rand(2, 3, 5, 6, generator=gen, dtype=torch.float64)
    ours = penalty_value("tv", g, 0.8, 0.4, smoothing=smoothing)
    reference = total_variation(g, lateral_weight=0.8, axial_weight=0.4, smoothing=smoothing, per_volume=True)
    assert torch.allclose(ours, reference, rtol=1e-13)


def test_hessian_penalty_is_the_frobenius_norm_summed(rng):
    g = rng.normal(size=(3, 4, 5))
    comps = _hessian_np(g, *WEIGHTS)
    expected = np.sqrt((comps**2).sum(0) + 0.1**2).sum() - 0.1 * g.size
    assert float(penalty_value("hessian", torch.from_numpy(g), *WEIGHTS, smoothing=0.1)) == pytest.approx(expected, rel=1e-13)
    # an affine volume has no second differences away from the far edges' zero padding
    z, y, x = np.meshgrid(np.arange(3), np.arange(4), np.arange(5), indexing="ij")
    affine = torch.from_numpy(1.0 + 0.5 * z - 0.2 * y + 0.3 * x)
    assert torch.allclose(hessian(affine)[..., :-2, :-2, :-2], torch.zeros((), dtype=torch.float64), atol=1e-13)


@pytest.mark.parametrize("kind", ["tv", "hessian"])
def test_penalty_gradient_against_autograd_and_gradcheck(kind, gen):
    g = torch.rand(2, 3, 4, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    eps = torch.tensor([0.05, 0.2], dtype=torch.float64)
    value = penalty_value(kind, g, *WEIGHTS, smoothing=eps).sum()
    (auto,) = torch.autograd.grad(value, g)
    ours = penalty_gradient(kind, g.detach(), eps, *WEIGHTS)
    assert torch.allclose(ours, auto, rtol=1e-12, atol=1e-13)
    assert torch.autograd.gradcheck(lambda v: penalty_value(kind, v, *WEIGHTS, smoothing=eps), (g,))
    bound = 2 * (WEIGHTS[1] + 2 * WEIGHTS[0])
    if kind == "tv":
        assert float(ours.abs().max()) <= bound + 1e-12


def test_axis_weights():
    assert axis_weights(2.0, 0.5) == (1.0, 0.25)
    with pytest.raises(ValueError, match="> 0"):
        axis_weights(0.0, 1.0)


def test_dual_ball_projection_is_the_nearest_point(gen):
    p = 3 * torch.randn(2, 3, 2, 3, 3, generator=gen, dtype=torch.float64)
    radius = torch.tensor([1.0, 2.5], dtype=torch.float64)
    q = project_dual_ball(p, radius)
    norms_p = torch.linalg.vector_norm(p, dim=1, keepdim=True)
    norms_q = torch.linalg.vector_norm(q, dim=1)
    r = radius.view(2, 1, 1, 1, 1)
    assert bool((norms_q <= radius.view(2, 1, 1, 1) + 1e-12).all())
    inside = norms_p <= r
    assert torch.equal(torch.where(inside, q, p), p)
    # outside: along p at distance |p| − r, the nearest point of the ball
    assert torch.allclose(torch.where(inside, p, q), torch.where(inside, p, p * r / norms_p), rtol=1e-13)


def _primal(x, v, t, D, kind):
    Lx = apply_operator(kind, x, *WEIGHTS)
    return 0.5 * ((x - v) ** 2 / D).sum() + t * torch.linalg.vector_norm(Lx, dim=1).sum()


@pytest.mark.parametrize("kind", ["tv", "hessian"])
def test_prox_reaches_its_minimum(kind, gen):
    v = torch.randn(1, 2, 3, 4, generator=gen, dtype=torch.float64)
    D = 0.5 + torch.rand(1, 2, 3, 4, generator=gen, dtype=torch.float64)
    t = 0.3
    res = prox_nonnegative(v, t, kind, metric=D, lateral_weight=WEIGHTS[0], axial_weight=WEIGHTS[1], iterations=20000)
    assert bool((res.x >= 0).all())
    best = _primal(res.x, v, t, D, kind)
    assert float(res.gap[0]) < 1e-8 * max(1.0, float(best))  # the dual bound certifies the minimum
    # no feasible point nearby does better (a brute-force look around the minimiser)
    for _ in range(300):
        trial = (res.x + 0.05 * torch.randn(res.x.shape, generator=gen, dtype=torch.float64)).clamp(min=0)
        assert float(_primal(trial, v, t, D, kind)) >= float(best) - 1e-9
    # and scipy's bounded minimiser of the same objective, started from v⁺, does not do better either
    from scipy.optimize import minimize

    def objective(flat):
        return float(_primal(torch.from_numpy(flat).view_as(v), v, t, D, kind))

    other = minimize(objective, v.clamp(min=0).flatten().numpy(), method="Powell",
                     bounds=[(0, None)] * v.numel(), options={"xtol": 1e-10, "ftol": 1e-12, "maxiter": 200000})
    assert float(best) <= other.fun + 1e-9


def test_prox_limits(gen):
    v = torch.randn(2, 2, 3, 3, generator=gen, dtype=torch.float64)
    assert torch.equal(prox_nonnegative(v, 0.0).x, v.clamp(min=0))
    # a strength far above the data's variation leaves the constant closest to v (TV's null space), ≥ 0
    res = prox_nonnegative(v + 1.0, 1e3, "tv", iterations=3000)
    mean = (v + 1.0).flatten(1).mean(1).clamp(min=0).view(2, 1, 1, 1)
    assert torch.allclose(res.x, mean.expand_as(res.x), atol=1e-6)
