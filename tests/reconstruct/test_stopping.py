"""Data-driven stopping of Richardson–Lucy: the discrepancy principle and the held-out likelihood."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.stats import poisson

from lfdeconv import LightFieldProjector
from lfdeconv.reconstruct import RichardsonLucy
from lfdeconv.reconstruct.stopping import (
    DiscrepancyStop,
    HoldoutStop,
    discrepancy,
    expected_discrepancy,
    make_stop_rule,
    poisson_thinning,
)
from lfdeconv.simulate import simulate_psf
from lfdeconv.simulate.phantom import make_phantom


@pytest.fixture(scope="module")
def beads():
    """Beads seen through a small simulated light-field PSF, with Poisson noise: RL overfits them."""
    H = simulate_psf("small", [-3.0, 0.0, 3.0], dtype=torch.float64, kernel_shape=(21, 21)).H
    P = LightFieldProjector(H, background=1.0)
    truth = torch.from_numpy(make_phantom("beads", (3, 42, 42), 10, np.random.default_rng(0))) * 1000
    f = torch.poisson(P(truth), generator=torch.Generator().manual_seed(1))
    return P, truth, f


def _pearson(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(np.corrcoef(a.flatten().numpy(), b.flatten().numpy())[0, 1])


@pytest.mark.parametrize("mu", [1e-5, 0.05, 0.7, 3.0, 40.0, 99.0, 250.0, 1000.0])
def test_expected_discrepancy_is_the_poisson_mean_of_2kl(mu):
    n = np.arange(0, int(mu + 30 * math.sqrt(mu) + 60))
    p = poisson.pmf(n, mu)
    kl = np.where(n > 0, n * np.log(np.maximum(n, 1) / mu), 0.0) - n + mu
    exact = 2 * np.sum(p * kl)
    got = float(expected_discrepancy(torch.tensor([mu]))[0])
    assert got == pytest.approx(exact, rel=2e-4), (mu, got, exact)


def test_expected_discrepancy_limits():
    e = expected_discrepancy(torch.tensor([0.0, 1e4, 1e8]))
    assert float(e[0]) == 0.0
    assert float(e[1]) == pytest.approx(1 + 1 / 6e4, rel=1e-8) and float(e[2]) == pytest.approx(1.0, abs=1e-8)


def test_discrepancy_matches_a_slow_loop(rng):
    f = rng.poisson(3.0, size=(2, 5, 4)).astype(float)
    mu = rng.uniform(0.5, 6.0, size=f.shape)
    slow = []
    for b in range(2):
        total = 0.0
        for y in range(5):
            for x in range(4):
                d, m = f[b, y, x], mu[b, y, x]
                total += (d * math.log(d / m) if d > 0 else 0.0) - d + m
        slow.append(2 * total / 20)
    assert np.allclose(discrepancy(torch.from_numpy(mu), torch.from_numpy(f)).numpy(), slow, rtol=1e-13)


def test_poisson_thinning_splits_every_count_reproducibly():
    f = torch.poisson(torch.full((64, 64), 20.0), generator=torch.Generator().manual_seed(0)) + 0.25
    fit, held = poisson_thinning(f, 0.1, torch.Generator().manual_seed(5))
    assert torch.equal(fit + held, f.double()) and bool((held >= 0).all()) and bool((fit >= 0).all())
    assert float(held.sum() / f.sum()) == pytest.approx(0.1, abs=0.01)
    again = poisson_thinning(f, 0.1, torch.Generator().manual_seed(5))[1]
    other = poisson_thinning(f, 0.1, torch.Generator().manual_seed(6))[1]
    assert torch.equal(held, again) and not torch.equal(held, other)


def test_holdout_stops_near_the_iteration_of_least_error(beads):
    P, truth, f = beads
    scores: list[float] = []
    RichardsonLucy(P, max_iter=80)(f, callback=lambda k, v, s: scores.append(_pearson(v, truth)) and False)
    best = int(np.argmax(scores)) + 1  # scores[j] is the volume after j + 1 iterations, g_(j+1)
    assert 5 < best < 70 and scores[-1] < scores[best - 1] - 0.05  # RL overfits here
    rl = RichardsonLucy(P, max_iter=80, stop=HoldoutStop(0.1, patience=5, seed=0))
    volume = rl(f)
    chosen = rl.history.stop_rule["chosen_iteration"][0]
    assert rl.history.stop_reason.startswith("holdout") and rl.history.iterations == chosen + 6
    assert abs(chosen - best) <= 10 and _pearson(volume, truth) > scores[best - 1] - 0.02, (chosen, best)
    assert torch.equal(volume, RichardsonLucy(P, max_iter=80, stop=HoldoutStop(0.1, patience=5, seed=0))(f))


def test_holdout_returns_the_rl_iterate_of_the_thinned_data(beads):
    P, _, f = beads
    rule = HoldoutStop(0.2, patience=3, seed=2)
    volume = RichardsonLucy(P, max_iter=60, stop=rule)(f)
    k = rule.summary()["chosen_iteration"][0]
    fit, _ = poisson_thinning(f, 0.2, torch.Generator().manual_seed(2))
    curve = [c[0] for c in rule.curve]
    assert curve[k] == min(curve) and all(c >= curve[k] for c in curve[k + 1:])
    assert torch.allclose(volume, RichardsonLucy(P, max_iter=k)(fit / 0.8), rtol=1e-12, atol=0)


def test_discrepancy_stops_at_the_first_iteration_under_its_expected_value(beads):
    P, _, f = beads
    rule = DiscrepancyStop()
    volume = RichardsonLucy(P, max_iter=80, stop=rule)(f)
    k = rule.summary()["chosen_iteration"][0]
    ratios = [c[0] for c in rule.curve]
    assert ratios[k] <= 1.0 < min(ratios[:k]) and k > 2
    assert torch.equal(volume, RichardsonLucy(P, max_iter=k)(f))


def test_a_batch_stops_each_image_on_its_own(beads):
    P, _, f = beads
    dim = torch.poisson(P(torch.full((3, 42, 42), 5.0, dtype=torch.float64)), generator=torch.Generator().manual_seed(3))
    both = RichardsonLucy(P, max_iter=60, stop=DiscrepancyStop())(torch.stack([f, dim]))
    for image, volume in zip((f, dim), both):
        alone = RichardsonLucy(P, max_iter=60, stop=DiscrepancyStop())(image)
        assert torch.allclose(volume, alone, rtol=1e-12, atol=1e-12)


def test_make_stop_rule_names_and_errors():
    assert make_stop_rule("none") is None
    assert isinstance(make_stop_rule("discrepancy"), DiscrepancyStop)
    assert make_stop_rule("holdout", held_out=0.3, patience=2, seed=4).summary()["held_out"] == 0.3
    with pytest.raises(ValueError, match="unknown stop rule"):
        make_stop_rule("early")
    with pytest.raises(ValueError, match="held-out fraction"):
        HoldoutStop(1.0)
    with pytest.raises(ValueError, match="patience"):
        HoldoutStop(0.1, patience=0)
