"""Data-fidelity terms, as pure functions of the expected image ``H g + b`` and the data ``f``."""
from __future__ import annotations

import torch


def poisson_nll(expected: torch.Tensor, data: torch.Tensor, reduce_dims: tuple[int, ...] | None = None) -> torch.Tensor:
    """Poisson negative log-likelihood ``Σ (μ − f log μ)``, without the data-only term ``log f!``.

    ``0 · log 0`` counts as 0, also in the gradient (``∂/∂μ = 1`` where ``f = 0``, even at
    ``μ = 0``); ``μ = 0`` where ``f > 0`` gives ``+inf`` (an impossible model). Accumulated in
    float64. ``reduce_dims`` defaults to all dimensions (a scalar); pass
    ``(-2, -1)`` for one value per image of a batch.
    """
    mu = expected.to(torch.float64)
    f = data.to(torch.float64)
    # log of 1 where f = 0: a bare where(f > 0, f log μ, 0) would back-propagate 0 · (0 / 0) = NaN at μ = 0
    log_term = f * torch.log(torch.where(f > 0, mu, torch.ones_like(mu)))
    value = mu - log_term
    return value.sum() if reduce_dims is None else value.sum(dim=reduce_dims)


def least_squares(expected: torch.Tensor, data: torch.Tensor, reduce_dims: tuple[int, ...] | None = None) -> torch.Tensor:
    """``½ Σ (μ − f)²``, accumulated in the input dtype (differentiable)."""
    value = 0.5 * (expected - data) ** 2
    return value.sum() if reduce_dims is None else value.sum(dim=reduce_dims)
