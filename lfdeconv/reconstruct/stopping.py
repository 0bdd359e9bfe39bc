"""Data-driven stopping for Richardson–Lucy: the discrepancy principle and a held-out likelihood.

RL fits the noise as it goes on (in a light field, the lenslet-periodic artifact near the native
plane grows with the iterations), so the iteration count is a regularization parameter. Both rules
here choose it from the data; pass one as ``RichardsonLucy(P, stop=...)`` (or
``reconstruction.stop.rule`` in a run config).

* :class:`DiscrepancyStop` (Bertero et al., Inverse Problems 26:105004, 2010): stop at the first
  iteration ``k`` where ``D_k = (2/N) Σ KL(f, μ_k) ≤ τ · T_k``, with ``KL(f, μ) = f log(f/μ) − f + μ``
  and ``μ_k = H g_k + b``. The target ``T_k = (1/N) Σ e(μ_k)`` is the discrepancy the noise itself
  gives on average, ``e(μ) = E[2 KL(F, μ)]`` for ``F ~ Poisson(μ)`` (:func:`expected_discrepancy`):
  about 1 for bright pixels (``1 + 1/(6μ)``), less below a few counts (0.47 at μ = 0.1), which the
  plain rule ``D ≈ 1`` ignores.
* :class:`HoldoutStop` (Poisson thinning, "data fission"): each count is kept for the fit with
  probability ``1 − p`` and held out otherwise (binomially, from a seeded generator), so the two
  parts are independent Poisson images with means ``(1 − p) μ`` and ``p μ``. RL fits ``f_fit / (1 − p)``
  (the same mean as ``f``, the same background) and the rule follows the held-out NLL of
  ``f_held`` under ``p μ_k``; it returns the iterate with the least held-out NLL once that has not
  fallen for ``patience`` iterations.

Assumptions (both rules): the data are photon counts — in a run config, ``f = gain · H g + b`` with
gain and offset known from the model (a camera's ADU must be converted to photons first, otherwise
the noise level the rules compare with is wrong); non-integer counts are thinned by their integer
part and one Bernoulli draw for the fraction. A batch ``(B, Y, X)`` stops per image: each keeps the
volume its own rule chose while the others go on.
"""
from __future__ import annotations

import math
from functools import lru_cache
from typing import Literal

import numpy as np
import torch

from lfdeconv.reconstruct.data import prepare_image

StopRuleName = Literal["none", "discrepancy", "holdout"]
STOP_RULES: tuple[str, ...] = ("none", "discrepancy", "holdout")

__all__ = ["STOP_RULES", "DiscrepancyStop", "HoldoutStop", "discrepancy", "expected_discrepancy",
           "make_stop_rule", "poisson_thinning"]

#: Above this mean, ``e(μ) = 1 + 1/(6μ) + 1/(6μ²)`` (error below 1e-6); below it, a table of exact sums.
_ASYMPTOTIC_FROM = 100.0
_TABLE_FROM = 1e-6
_TABLE_POINTS = 801


@lru_cache(maxsize=1)
def _expected_discrepancy_table() -> tuple[np.ndarray, np.ndarray]:
    """``(log μ, e(μ))`` on a log grid from 1e-6 to 100, by summing the Poisson probabilities."""
    from scipy.stats import poisson

    mus = np.geomspace(_TABLE_FROM, _ASYMPTOTIC_FROM, _TABLE_POINTS)
    n = np.arange(0, int(_ASYMPTOTIC_FROM + 20 * math.sqrt(_ASYMPTOTIC_FROM) + 40))
    n_log_n = np.where(n > 1, n * np.log(np.maximum(n, 1)), 0.0)
    values = np.array([2.0 * (np.sum(poisson.pmf(n, mu) * n_log_n) - mu * math.log(mu)) for mu in mus])
    return np.log(mus), values


def expected_discrepancy(mu: torch.Tensor) -> torch.Tensor:
    """``e(μ) = E[2 KL(F, μ)]`` for ``F ~ Poisson(μ)``, elementwise, float64 (the shape of ``mu``).

    Exact sums on a table (1e-6 ≤ μ ≤ 100, interpolated in ``log μ``), the asymptotic series
    ``1 + 1/(6μ) + 1/(6μ²)`` above, ``−2 μ log μ`` below; 0 at μ = 0.
    """
    m = mu.to(torch.float64)
    log_grid, values = _expected_discrepancy_table()
    grid = torch.as_tensor(log_grid, device=m.device)
    table = torch.as_tensor(values, device=m.device)
    h = (log_grid[-1] - log_grid[0]) / (len(log_grid) - 1)
    log_mu = torch.log(m.clamp(min=_TABLE_FROM, max=_ASYMPTOTIC_FROM))
    position = ((log_mu - grid[0]) / h).clamp(0, len(log_grid) - 1 - 1e-9)
    i = position.floor().long()
    w = position - i
    inside = table[i] * (1 - w) + table[(i + 1).clamp(max=len(log_grid) - 1)] * w
    safe = m.clamp(min=1e-300)
    out = torch.where(m > _ASYMPTOTIC_FROM, 1 + 1 / (6 * safe) + 1 / (6 * safe**2), inside)
    out = torch.where(m < _TABLE_FROM, -2 * safe * torch.log(safe), out)
    return torch.where(m > 0, out, torch.zeros_like(out))


def discrepancy(mu: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    """``(2/N) Σ KL(f, μ)`` per image of ``(B, Y, X)`` tensors, ``(B,)`` float64 (``0 log 0 = 0``; ``+inf`` where μ = 0 < f)."""
    m, d = mu.to(torch.float64), f.to(torch.float64)
    log_ratio = torch.log(torch.where(d > 0, d, torch.ones_like(d)) / torch.where(d > 0, m, torch.ones_like(m)))
    kl = torch.where(d > 0, d * log_ratio, torch.zeros_like(d)) - d + m
    return 2.0 * kl.flatten(1).mean(1)


def poisson_thinning(image: torch.Tensor, held_out: float, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Split counts ``f`` into ``(f_fit, f_held)``, ``f_fit + f_held = f``, each count held out with probability ``held_out``.

    Integer part binomially, the fraction by one Bernoulli draw (so ``E[f_held] = held_out · f``);
    float64, on the generator's device (CPU by default), in the shape of ``image``.
    """
    if not 0 < held_out < 1:
        raise ValueError(f"the held-out fraction must be in (0, 1), got {held_out}")
    f = image.to(device=generator.device, dtype=torch.float64)
    whole = torch.floor(f)
    prob = torch.full_like(f, held_out)
    held = torch.binomial(whole, prob, generator=generator)
    fraction = f - whole
    held = held + fraction * (torch.rand(f.shape, generator=generator, dtype=torch.float64, device=f.device) < held_out)
    return f - held, held


class _PerImage:
    """Book-keeping shared by the rules: per image, the chosen iteration and the volume kept for it."""

    name = ""

    def __init__(self) -> None:
        self.reason = ""
        self.chosen: torch.Tensor | None = None  # (B,) long, −1: none yet
        self.kept: torch.Tensor | None = None  # (B, n_z, Y, X), scaled volumes
        self.curve: list[list[float]] = []

    def _keep(self, k: int, y: torch.Tensor, which: torch.Tensor) -> None:
        if self.kept is None:
            self.kept = y.clone()
            self.chosen = torch.full((y.shape[0],), -1, dtype=torch.long)
        mask = which.to(y.device).view(-1, *([1] * (y.ndim - 1)))
        self.kept = torch.where(mask, y, self.kept)
        self.chosen[which.cpu()] = k

    def volume(self, g: torch.Tensor) -> torch.Tensor:
        """The kept volume of each image that chose one, ``g`` for the others."""
        if self.kept is None or self.chosen is None:
            return g
        mask = (self.chosen >= 0).to(g.device).view(-1, *([1] * (g.ndim - 1)))
        return torch.where(mask, self.kept, g)

    def summary(self) -> dict:
        chosen = [] if self.chosen is None else [int(c) for c in self.chosen]
        return {"rule": self.name, "chosen_iteration": chosen, "curve": self.curve, **self._settings()}

    def _settings(self) -> dict:
        return {}


class DiscrepancyStop(_PerImage):
    """Stop each image at the first iteration with ``D_k ≤ factor · T_k`` (module docstring).

    ``chosen_iteration`` in the summary is that ``k`` (−1: never reached, the last iterate is returned);
    ``curve`` holds ``[D_k / T_k]`` per image and iteration.
    """

    name = "discrepancy"

    def __init__(self, factor: float = 1.0) -> None:
        super().__init__()
        if not factor > 0:
            raise ValueError(f"the discrepancy factor must be > 0, got {factor}")
        self.factor = float(factor)
        self._f: torch.Tensor | None = None

    def begin(self, image: torch.Tensor | np.ndarray, clamp_negative: bool = False) -> torch.Tensor:
        prepared = prepare_image(image, dtype=torch.float64, clamp_negative=clamp_negative).image
        self.__init__(self.factor)
        self._f = prepared if prepared.ndim == 3 else prepared[None]
        return image

    def observe(self, k: int, y: torch.Tensor, mu: torch.Tensor) -> bool:
        f = self._f.to(mu.device)
        ratio = discrepancy(mu, f) / expected_discrepancy(mu).flatten(1).mean(1).clamp(min=1e-300)
        self.curve.append([float(r) for r in ratio])
        done = self.chosen >= 0 if self.chosen is not None else torch.zeros(y.shape[0], dtype=torch.bool)
        reached = (ratio.cpu() <= self.factor) & ~done
        if bool(reached.any()):
            self._keep(k, y, reached)
        if bool((self.chosen >= 0).all()) if self.chosen is not None else False:
            self.reason = f"discrepancy: 2/N Σ KL(f, Hg+b) reached {self.factor:g} × its expected value"
            return True
        return False

    def _settings(self) -> dict:
        return {"factor": self.factor}


class HoldoutStop(_PerImage):
    """Fit a thinned copy of the data; keep the iterate with the least held-out NLL (module docstring).

    ``chosen_iteration`` is that iterate's ``k``; ``curve`` holds the held-out NLL per image and
    iteration (without ``log f!``).
    """

    name = "holdout"

    def __init__(self, held_out: float = 0.1, patience: int = 5, seed: int = 0) -> None:
        super().__init__()
        if not 0 < held_out < 1:
            raise ValueError(f"the held-out fraction must be in (0, 1), got {held_out}")
        if patience < 1:
            raise ValueError(f"patience must be ≥ 1 iteration, got {patience}")
        self.held_out, self.patience, self.seed = float(held_out), int(patience), int(seed)
        self._held: torch.Tensor | None = None
        self._best: torch.Tensor | None = None

    def begin(self, image: torch.Tensor | np.ndarray, clamp_negative: bool = False) -> torch.Tensor:
        prepared = prepare_image(image, dtype=torch.float64, clamp_negative=clamp_negative).image
        self.__init__(self.held_out, self.patience, self.seed)
        fit, held = poisson_thinning(prepared, self.held_out, torch.Generator().manual_seed(self.seed))
        self._held = held if held.ndim == 3 else held[None]
        return fit / (1.0 - self.held_out)

    def observe(self, k: int, y: torch.Tensor, mu: torch.Tensor) -> bool:
        held = self._held.to(mu.device)
        expected = self.held_out * mu.to(torch.float64)
        log_term = held * torch.log(torch.where(held > 0, expected, torch.ones_like(expected)))
        nll = (expected - log_term).flatten(1).sum(1).cpu()
        self.curve.append([float(v) for v in nll])
        improved = torch.ones_like(nll, dtype=torch.bool) if self._best is None else nll < self._best
        self._best = nll if self._best is None else torch.where(improved, nll, self._best)
        if bool(improved.any()):
            self._keep(k, y, improved)
        if k - int(self.chosen.min()) >= self.patience:
            self.reason = f"holdout: the held-out likelihood has not improved for {self.patience} iterations"
            return True
        return False

    def _settings(self) -> dict:
        return {"held_out": self.held_out, "patience": self.patience, "seed": self.seed}


def make_stop_rule(rule: str, *, held_out: float = 0.1, patience: int = 5, seed: int = 0,
                   factor: float = 1.0) -> DiscrepancyStop | HoldoutStop | None:
    """The rule named ``rule`` (``none`` gives None), for ``RichardsonLucy(stop=...)``."""
    if rule == "none":
        return None
    if rule == "discrepancy":
        return DiscrepancyStop(factor)
    if rule == "holdout":
        return HoldoutStop(held_out, patience, seed)
    raise ValueError(f"unknown stop rule {rule!r}; choose one of {list(STOP_RULES)}")
