"""Adjoint checks for linear operators, for tests and for users who write their own projectors.

Both helpers take plain callables, so they work for :class:`lfdeconv.LightFieldProjector` and for
any other linear map between tensors.
"""
from __future__ import annotations

from typing import Callable

import torch

LinearMap = Callable[[torch.Tensor], torch.Tensor]


def dot_test(forward: LinearMap, adjoint: LinearMap, x: torch.Tensor, y: torch.Tensor) -> float:
    """Normalized dot-test error ``|⟨A x, y⟩ − ⟨x, Aᵀ y⟩| / (‖A x‖‖y‖ + ‖x‖‖Aᵀ y‖)`` (docs/theory.md#adjointness-and-how-it-is-verified).

    Inner products and norms are accumulated in float64 whatever the operators' dtype. About
    1e-16 in float64 and 1e-7 in float32 for an exact adjoint; an adjoint that is off by a
    constant factor or a shift gives an error of order one.
    """
    Ax = forward(x).detach().to(torch.float64)
    ATy = adjoint(y).detach().to(torch.float64)
    x64, y64 = x.detach().to(torch.float64), y.detach().to(torch.float64)
    lhs = torch.sum(Ax * y64)
    rhs = torch.sum(x64 * ATy)
    scale = torch.linalg.vector_norm(Ax) * torch.linalg.vector_norm(y64) + torch.linalg.vector_norm(x64) * torch.linalg.vector_norm(ATy)
    if float(scale) == 0.0:
        return 0.0
    return float(torch.abs(lhs - rhs) / scale)


def autograd_adjoint(forward: LinearMap, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``Aᵀ y`` computed by autograd: the vector–Jacobian product of ``forward`` at ``x`` with cotangent ``y``."""
    _, vjp = torch.func.vjp(forward, x.detach())
    return vjp(y)[0]
