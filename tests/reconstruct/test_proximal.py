"""Poisson proximal gradient with TV / Hessian penalties, and the discrepancy rule for its strength."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lfdeconv import LightFieldProjector
from lfdeconv.reconstruct import RichardsonLucy, poisson_nll
from lfdeconv.reconstruct.penalties import penalty_value
from lfdeconv.reconstruct.proximal import PoissonProximalGradient
from lfdeconv.reconstruct.rl_tv import RichardsonLucyTV
from lfdeconv.reconstruct.stopping import discrepancy, expected_discrepancy
from lfdeconv.reconstruct.strength import discrepancy_strength

from tests.conftest import random_psf


def problem(gen, dtype=torch.float64, background=0.5, photons=50.0):
    H = random_psf((3, 3, 3, 9, 9), gen, dtype)
    P = LightFieldProjector(H, background=background)
    truth = torch.rand((3, 15, 15), generator=gen, dtype=dtype)
    f = torch.poisson(P(truth).double() * photons, generator=gen).to(dtype)
    return P, f


def objective(P, f, g, penalty, strength):
    lam = strength * float(P.sensitivity(f.shape).mean())
    return float(poisson_nll(P(g), f)) + lam * float(penalty_value(penalty, g))


def test_strength_zero_is_richardson_lucy(gen):
    P, f = problem(gen)
    pg = PoissonProximalGradient(P, max_iter=10)
    volume = pg(f)
    assert pg.history.step == [1.0] * 10
    assert torch.allclose(volume, RichardsonLucy(P, max_iter=10)(f), rtol=1e-11, atol=0)


@pytest.mark.parametrize("penalty", ["tv", "hessian"])
def test_the_objective_never_increases_and_is_the_one_reported(penalty, gen):
    P, f = problem(gen)
    pg = PoissonProximalGradient(P, penalty=penalty, strength=0.05, max_iter=30, axial_weight=0.5)
    volume = pg(f)
    J = np.array(pg.history.objective + [pg.history.final_objective])
    assert bool((np.diff(J) <= 1e-12 * abs(J[0])).all()) and J[-1] < J[0]
    assert bool((volume >= 0).all())
    # the reported objective is the definition's, in the data's units
    lam = pg.history.lam
    expected = float(poisson_nll(P(volume), f)) + lam * float(penalty_value(penalty, volume, 1.0, 0.5))
    assert pg.history.final_objective == pytest.approx(expected, rel=1e-10)


def test_it_solves_the_same_map_problem_as_rl_tv(gen):
    """Where one-step-late RL-TV converges (a weak strength), both reach the same objective."""
    P, f = problem(gen)
    strength = 0.001
    pg = PoissonProximalGradient(P, penalty="tv", strength=strength, max_iter=300, inner_iter=50)(f)
    rl = RichardsonLucyTV(P, strength=strength, smoothing=1e-6, max_iter=300)(f)
    a, b = objective(P, f, pg, "tv", strength), objective(P, f, rl, "tv", strength)
    assert abs(a - b) <= 1e-5 * abs(a)


def test_a_stronger_penalty_gives_a_smaller_penalty(gen):
    P, f = problem(gen)
    values = [float(penalty_value("hessian", PoissonProximalGradient(P, penalty="hessian", strength=s, max_iter=30)(f)))
              for s in (0.0, 0.01, 0.1)]
    assert values[0] > values[1] > values[2]


def test_scaling_batching_and_errors(gen):
    P, f = problem(gen, background=None)
    a = PoissonProximalGradient(P, strength=0.05, max_iter=15)(f)
    b = PoissonProximalGradient(P, strength=0.05, max_iter=15)(f * 1024.0)
    assert torch.allclose(b, a * 1024.0, rtol=1e-8, atol=0)
    f2 = torch.poisson(f * 2.0, generator=gen)
    both = PoissonProximalGradient(P, strength=0.05, max_iter=15)(torch.stack([f, f2]))
    assert torch.allclose(both[0], a, rtol=1e-10, atol=1e-10)
    with pytest.raises(ValueError, match="unknown penalty"):
        PoissonProximalGradient(P, penalty="l2")
    with pytest.raises(ValueError, match="strength"):
        PoissonProximalGradient(P, strength=-1.0)


def test_discrepancy_strength_hits_its_target(gen):
    H = random_psf((2, 3, 3, 5, 5), gen, torch.float64)
    P = LightFieldProjector(H, background=0.5)
    f = torch.poisson(P(torch.rand((2, 12, 12), generator=gen, dtype=torch.float64)) * 20, generator=gen)

    def solve(strength):
        volume = PoissonProximalGradient(P, penalty="tv", strength=strength, max_iter=40)(f)
        return volume, P(volume)

    choice, volume = discrepancy_strength(solve, f, bracket=(1e-4, 1.0), max_runs=10)
    assert choice.reason == "discrepancy reached its target", choice
    mu = P(volume)[None]
    ratio = float(discrepancy(mu, f[None])[0]) / float(expected_discrepancy(mu).mean())
    assert abs(ratio - 1) <= 0.01 and ratio == pytest.approx(choice.discrepancy / choice.target, rel=1e-12)
    # the discrepancy grows with the strength, so the runs bracket the choice
    runs = sorted(choice.runs, key=lambda r: r["strength"])
    ratios = [r["discrepancy"] / r["target"] for r in runs]
    assert all(x <= y + 1e-9 for x, y in zip(ratios, ratios[1:]))


def test_discrepancy_strength_at_the_ends_of_its_bracket():
    f = torch.full((4, 4), 10.0, dtype=torch.float64)

    def solver(offset):  # an expected image whose misfit grows with the strength
        return lambda s: (torch.tensor(s), f * (1 + offset + s))

    low, _ = discrepancy_strength(solver(1.0), f, bracket=(0.1, 1.0))  # misfit everywhere: the weakest
    assert low.strength == 0.1 and "weakest" in low.reason and len(low.runs) == 1
    perfect = lambda s: (torch.tensor(s), f + 0 * s)  # noqa: E731  (fits better than the noise at any strength)
    high, volume = discrepancy_strength(perfect, f, bracket=(0.1, 1.0))
    assert high.strength == 1.0 and "strongest" in high.reason and float(volume) == 1.0
    with pytest.raises(ValueError, match="bracket"):
        discrepancy_strength(perfect, f, bracket=(1.0, 0.1))
    with pytest.raises(ValueError, match="one image"):
        discrepancy_strength(perfect, f[None])
    assert math.isfinite(high.discrepancy)
