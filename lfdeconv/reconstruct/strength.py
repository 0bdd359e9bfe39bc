"""The penalty strength from the data: the Poisson discrepancy principle (Bertero et al. 2010).

For a penalized reconstruction ``g_λ`` the discrepancy ``D(λ) = (2/N) Σ KL(f, A g_λ + b)`` grows with
the strength: a weak penalty fits the noise (``D`` below what noise gives), a strong one misses the
signal. :func:`discrepancy_strength` solves ``D(λ) = factor · T(λ)`` over ``λ``, where ``T`` is the
discrepancy the noise itself gives on average at the model (:func:`~lfdeconv.reconstruct.stopping.expected_discrepancy`;
``T ≈ 1`` for bright pixels, as in Bertero et al.'s rule, less at a few counts), by a few bracketed
runs: false position (the Illinois variant) on ``log(D / T)`` against ``log λ``, inside the bracket.

Assumptions: the data are photon counts (``f ~ Poisson(A g + b)``, camera gain and offset known in
the model: ADU must be converted to photons); each run is solved as far as its iteration count
allows, and ``D`` is taken where it stopped; one image at a time.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import torch

from lfdeconv.reconstruct.stopping import discrepancy, expected_discrepancy

__all__ = ["StrengthChoice", "discrepancy_strength"]

#: ``solve(strength) -> (volume, expected image A g + b in the data's units, (Y, X))``.
Solver = Callable[[float], tuple[torch.Tensor, torch.Tensor]]


@dataclass
class StrengthChoice:
    """The strength chosen and the runs that chose it (``runs``: ``{strength, discrepancy, target}`` each)."""

    strength: float
    discrepancy: float
    target: float
    reason: str
    runs: list[dict] = field(default_factory=list)

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def discrepancy_strength(solve: Solver, image: torch.Tensor, *, bracket: tuple[float, float] = (1e-4, 1.0),
                         factor: float = 1.0, tolerance: float = 0.01, max_runs: int = 7) -> tuple[StrengthChoice, torch.Tensor]:
    """Choose the strength whose reconstruction meets ``D = factor · T``; returns ``(choice, its volume)``.

    Parameters
    ----------
    solve : runs the method at a strength: ``(volume, A g + b)`` with the expected image in counts, ``(Y, X)``.
    image : the counts ``f``, ``(Y, X)``.
    bracket : the smallest and largest strength tried (> 0). Where the smallest already misses the
        target from above (too little signal to fit), it is chosen; where the largest still fits the
        noise, the largest; ``reason`` says which.
    factor : the target's multiple (1: the discrepancy principle).
    tolerance : stop when ``|D / (factor T) − 1| ≤ tolerance``.
    max_runs : the most runs of ``solve`` (≥ 2); the run closest to the target is kept.
    """
    lo, hi = float(bracket[0]), float(bracket[1])
    if not (0 < lo < hi < math.inf):
        raise ValueError(f"the strength bracket must satisfy 0 < low < high; got {bracket}")
    if max_runs < 2 or not factor > 0 or not tolerance > 0:
        raise ValueError(f"need max_runs ≥ 2, factor > 0 and tolerance > 0; got {max_runs}, {factor}, {tolerance}")
    f = torch.as_tensor(image)
    if f.ndim != 2:
        raise ValueError(f"the strength is chosen for one image (Y, X); got shape {tuple(f.shape)}")
    runs: list[dict] = []
    best: dict = {}
    last: dict = {}

    def run(strength: float) -> float:
        volume, expected = solve(strength)
        mu = expected.detach().to(torch.float64)[None]
        d = float(discrepancy(mu, f.to(mu)[None])[0])
        t = float(expected_discrepancy(mu).mean())
        misfit = math.log(max(d, 1e-300) / (factor * t))
        runs.append({"strength": strength, "discrepancy": d, "target": factor * t})
        last.update(misfit=misfit, volume=volume, strength=strength, d=d, t=factor * t)
        if not best or abs(misfit) < abs(best["misfit"]):
            best.update(last)
        return misfit

    def choice(reason: str) -> tuple[StrengthChoice, torch.Tensor]:
        return StrengthChoice(best["strength"], best["d"], best["t"], reason, runs), best["volume"]

    m_lo = run(lo)
    if m_lo >= 0:
        return choice("the weakest strength tried already misses the data by more than the noise")
    m_hi = run(hi)
    if m_hi <= 0:
        best.update(last)
        return choice("the strongest strength tried still fits the data closer than the noise")
    u_lo, u_hi = math.log(lo), math.log(hi)
    side = 0  # which end moved last: -1 low, +1 high (the Illinois rule halves the end that stays)
    for _ in range(max_runs - 2):
        if abs(best["misfit"]) <= math.log1p(tolerance):
            return choice("discrepancy reached its target")
        u = u_lo + (-m_lo / (m_hi - m_lo)) * (u_hi - u_lo)  # false position
        m = run(math.exp(u))
        if m > 0:
            u_hi, m_hi = u, m
            m_lo = m_lo / 2 if side == 1 else m_lo
            side = 1
        else:
            u_lo, m_lo = u, m
            m_hi = m_hi / 2 if side == -1 else m_hi
            side = -1
    reached = abs(best["misfit"]) <= math.log1p(tolerance)
    return choice("discrepancy reached its target" if reached else f"closest of {len(runs)} runs (max_runs)")
