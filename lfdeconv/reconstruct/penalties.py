"""Difference operators with exact adjoints, the convex penalties built on them, and their proximal map.

Two linear operators ``L`` act on a volume ``g`` of shape ``(B, n_z, Y, X)`` (or ``(n_z, Y, X)``):

* :func:`gradient`, ``(B, 3, n_z, Y, X)``: the weighted forward differences
  ``(w_a d_z, w_l d_y, w_l d_x)`` of :func:`lfdeconv.reconstruct.regularizers.finite_differences`
  (Neumann boundary: 0 on the last plane/row/column of each axis);
* :func:`hessian`, ``(B, 6, n_z, Y, X)``: the second differences ``w_a w_b D_a D_b g`` for
  ``a ≤ b`` with the mixed ones times √2, so that the Euclidean norm of a voxel's 6-vector is the
  Frobenius norm of its symmetric 3 × 3 Hessian.

The weights give anisotropic voxels their due: for a lateral voxel ``Δxy`` and a plane spacing
``Δz`` (µm), :func:`axis_weights` gives ``w_l = 1`` and ``w_a = Δxy / Δz`` (differences per
lateral voxel length), so that a TV penalty measures the same edge in µm along every axis.

The penalty of either operator is ``R(g) = Σ_voxels ‖(L g)_voxel‖₂`` (isotropic total variation,
or the second-order / Hessian–Frobenius penalty). :func:`penalty_gradient` is the gradient of its
smoothed form ``Σ √(‖L g‖² + ε²) − ε``. :func:`prox_nonnegative` solves the proximal problem

    min_{x ≥ 0}  ½ Σ (x − v)² / D  +  t R(x)

for a diagonal metric ``D > 0`` by the fast dual projected gradient of Beck & Teboulle (2009)
and reports its duality gap, a certificate of how far from the minimum it stopped.
"""
from __future__ import annotations

import math
from typing import Literal, NamedTuple

import torch

from lfdeconv.reconstruct.regularizers import finite_differences

PenaltyKind = Literal["tv", "hessian"]
PENALTIES: tuple[str, ...] = ("tv", "hessian")

__all__ = ["PENALTIES", "PenaltyKind", "ProxResult", "apply_operator", "apply_adjoint", "axis_weights",
           "difference_adjoint", "gradient", "gradient_adjoint", "hessian", "hessian_adjoint", "operator_norm_bound",
           "penalty_value", "penalty_gradient", "project_dual_ball", "prox_nonnegative"]

_PAIRS = ((1, 1), (2, 2), (3, 3), (1, 2), (1, 3), (2, 3))  # (a, b) axes of the batched volume: z=1, y=2, x=3


def axis_weights(plane_spacing_um: float, lateral_voxel_um: float) -> tuple[float, float]:
    """``(lateral_weight, axial_weight) = (1, Δxy / Δz)`` for planes ``Δz`` apart on a lateral grid of ``Δxy`` (µm)."""
    if not (plane_spacing_um > 0 and lateral_voxel_um > 0):
        raise ValueError(f"voxel sizes must be > 0 µm; got plane spacing {plane_spacing_um}, lateral {lateral_voxel_um}")
    return 1.0, float(lateral_voxel_um) / float(plane_spacing_um)


def _batched(volume: torch.Tensor) -> torch.Tensor:
    if volume.ndim == 4:
        return volume
    if volume.ndim == 3:
        return volume[None]
    raise ValueError(f"volume must be (n_z, Y, X) or (B, n_z, Y, X); got shape {tuple(volume.shape)}")


def _forward_difference(g: torch.Tensor, axis: int) -> torch.Tensor:
    """``g[i+1] − g[i]`` along ``axis``, 0 on the last index (any tensor)."""
    n = g.shape[axis]
    out = torch.zeros_like(g)
    if n > 1:
        out.narrow(axis, 0, n - 1).copy_(g.narrow(axis, 1, n - 1) - g.narrow(axis, 0, n - 1))
    return out


def difference_adjoint(p: torch.Tensor, axis: int) -> torch.Tensor:
    """The adjoint of the forward difference along ``axis``: ``q[i−1] − q[i]`` with ``q = p``, its last index set to 0."""
    n = p.shape[axis]
    out = torch.zeros_like(p)
    if n > 1:
        q = p.narrow(axis, 0, n - 1)
        out.narrow(axis, 0, n - 1).sub_(q)
        out.narrow(axis, 1, n - 1).add_(q)
    return out


def gradient(volume: torch.Tensor, lateral_weight: float = 1.0, axial_weight: float = 1.0) -> torch.Tensor:
    """Weighted forward differences ``(w_a d_z, w_l d_y, w_l d_x)``, shape ``(B, 3, n_z, Y, X)``."""
    d_z, d_y, d_x = finite_differences(volume)
    return torch.stack([axial_weight * d_z, lateral_weight * d_y, lateral_weight * d_x], dim=1)


def gradient_adjoint(field: torch.Tensor, lateral_weight: float = 1.0, axial_weight: float = 1.0) -> torch.Tensor:
    """The adjoint of :func:`gradient` (minus the weighted divergence): ``(B, 3, n_z, Y, X)`` → ``(B, n_z, Y, X)``."""
    w = (axial_weight, lateral_weight, lateral_weight)
    return sum(w[i] * difference_adjoint(field[:, i], i + 1) for i in range(3))


def _weight(axis: int, lateral_weight: float, axial_weight: float) -> float:
    return axial_weight if axis == 1 else lateral_weight


def hessian(volume: torch.Tensor, lateral_weight: float = 1.0, axial_weight: float = 1.0) -> torch.Tensor:
    """Weighted second differences ``(H_zz, H_yy, H_xx, √2 H_zy, √2 H_zx, √2 H_yx)``, ``(B, 6, n_z, Y, X)``.

    ``H_ab = w_a w_b D_a D_b g`` with the forward differences ``D`` of :func:`gradient` (which commute
    across axes), so ``Σ_c component_c²`` is the squared Frobenius norm of the symmetric Hessian.
    """
    g = _batched(volume)
    parts = []
    for a, b in _PAIRS:
        w = _weight(a, lateral_weight, axial_weight) * _weight(b, lateral_weight, axial_weight) * (1.0 if a == b else math.sqrt(2.0))
        parts.append(w * _forward_difference(_forward_difference(g, b), a))
    return torch.stack(parts, dim=1)


def hessian_adjoint(field: torch.Tensor, lateral_weight: float = 1.0, axial_weight: float = 1.0) -> torch.Tensor:
    """The adjoint of :func:`hessian`: ``(B, 6, n_z, Y, X)`` → ``(B, n_z, Y, X)``."""
    out = torch.zeros_like(field[:, 0])
    for c, (a, b) in enumerate(_PAIRS):
        w = _weight(a, lateral_weight, axial_weight) * _weight(b, lateral_weight, axial_weight) * (1.0 if a == b else math.sqrt(2.0))
        out += w * difference_adjoint(difference_adjoint(field[:, c], a), b)
    return out


def apply_operator(kind: PenaltyKind, volume: torch.Tensor, lateral_weight: float = 1.0, axial_weight: float = 1.0) -> torch.Tensor:
    """``L g`` for ``kind`` ``"tv"`` (:func:`gradient`) or ``"hessian"`` (:func:`hessian`)."""
    if kind == "tv":
        return gradient(volume, lateral_weight, axial_weight)
    if kind == "hessian":
        return hessian(volume, lateral_weight, axial_weight)
    raise ValueError(f"unknown penalty {kind!r}; choose one of {list(PENALTIES)}")


def apply_adjoint(kind: PenaltyKind, field: torch.Tensor, lateral_weight: float = 1.0, axial_weight: float = 1.0) -> torch.Tensor:
    """``Lᵀ p`` for ``kind`` ``"tv"`` or ``"hessian"``."""
    if kind == "tv":
        return gradient_adjoint(field, lateral_weight, axial_weight)
    if kind == "hessian":
        return hessian_adjoint(field, lateral_weight, axial_weight)
    raise ValueError(f"unknown penalty {kind!r}; choose one of {list(PENALTIES)}")


def operator_norm_bound(kind: PenaltyKind, lateral_weight: float = 1.0, axial_weight: float = 1.0) -> float:
    """An upper bound of ``‖L‖²``: ``4 Σ w²`` for the gradient, ``16 (Σ w²)²`` for the Hessian (``‖D_a‖² ≤ 4 w_a²``)."""
    total = axial_weight**2 + 2 * lateral_weight**2
    return 4.0 * total if kind == "tv" else 16.0 * total**2


def penalty_value(kind: PenaltyKind, volume: torch.Tensor, lateral_weight: float = 1.0, axial_weight: float = 1.0,
                  smoothing: float | torch.Tensor = 0.0) -> torch.Tensor:
    """``R(g) = Σ (√(‖(L g)_voxel‖² + ε²) − ε)`` per volume, shape ``(B,)`` (``ε = 0``: ``Σ ‖L g‖``).

    ``smoothing`` is ``ε`` in the volume's units: a number or ``(B,)`` (one per volume).
    """
    Lg = apply_operator(kind, volume, lateral_weight, axial_weight)
    eps = torch.as_tensor(smoothing, dtype=Lg.dtype, device=Lg.device).reshape(-1, 1, 1, 1)
    if bool((eps == 0).all()):
        per_voxel = torch.linalg.vector_norm(Lg, dim=1)
    else:
        per_voxel = torch.sqrt((Lg**2).sum(1) + eps**2) - eps
    return per_voxel.flatten(1).sum(1)


def penalty_gradient(kind: PenaltyKind, volume: torch.Tensor, smoothing: float | torch.Tensor,
                     lateral_weight: float = 1.0, axial_weight: float = 1.0) -> torch.Tensor:
    """``∇R_ε(g) = Lᵀ(L g / √(‖L g‖² + ε²))``, ``(B, n_z, Y, X)``; ``ε > 0`` (number or ``(B,)``, volume units).

    For ``"tv"`` this is ``−div(∇g / |∇g|_ε)``, the term of Dey et al.'s RL-TV; each entry is bounded
    by the row sums of ``|Lᵀ|`` (``2 (w_a + 2 w_l)`` for the gradient), whatever ``g`` and ``ε``.
    """
    Lg = apply_operator(kind, volume, lateral_weight, axial_weight)
    eps = torch.as_tensor(smoothing, dtype=Lg.dtype, device=Lg.device).reshape(-1, 1, 1, 1, 1)
    if not bool((eps > 0).all()):
        raise ValueError("penalty_gradient needs a smoothing ε > 0 (the unsmoothed penalty has no gradient at flat regions)")
    norm = torch.sqrt((Lg**2).sum(1, keepdim=True) + eps**2)
    return apply_adjoint(kind, Lg / norm, lateral_weight, axial_weight)


def project_dual_ball(field: torch.Tensor, radius: torch.Tensor | float) -> torch.Tensor:
    """Project each voxel's vector ``field[:, :, voxel]`` onto the ball ``‖·‖₂ ≤ radius`` (``(B,)`` or a number)."""
    r = torch.as_tensor(radius, dtype=field.dtype, device=field.device).reshape(-1, 1, 1, 1, 1)
    norm = torch.linalg.vector_norm(field, dim=1, keepdim=True)
    return field / torch.clamp(norm / r.clamp(min=torch.finfo(field.dtype).tiny), min=1.0)


class ProxResult(NamedTuple):
    """What :func:`prox_nonnegative` found."""

    x: torch.Tensor  # (B, n_z, Y, X), the (approximate) minimiser, ≥ 0
    dual: torch.Tensor  # (B, C, n_z, Y, X), the dual variable (reuse it as the next start)
    gap: torch.Tensor  # (B,), primal minus dual objective ≥ 0: a bound on how far x is from optimal


def prox_nonnegative(v: torch.Tensor, radius: torch.Tensor | float, kind: PenaltyKind = "tv", *,
                     metric: torch.Tensor | None = None, lateral_weight: float = 1.0, axial_weight: float = 1.0,
                     iterations: int = 50, dual_start: torch.Tensor | None = None) -> ProxResult:
    """``argmin_{x ≥ 0} ½ Σ (x − v)² / D + t Σ ‖(L x)_voxel‖`` by the fast dual projected gradient (FGP).

    Parameters
    ----------
    v : ``(B, n_z, Y, X)``, the point to project (volume units).
    radius : ``t ≥ 0``, a number or ``(B,)``; 0 gives ``max(v, 0)``.
    kind : ``"tv"`` or ``"hessian"`` (the operator ``L``).
    metric : ``D``, ``(B, n_z, Y, X)`` or broadcastable, > 0 where the voxel may move; ``D = 0``
        fixes ``x = max(v, 0)`` there. None: 1.
    iterations : dual iterations (each one ``L`` and one ``Lᵀ``).
    dual_start : a dual variable to start from (e.g. the last call's ``dual``), else 0.

    The dual of the problem is ``max_{‖p_voxel‖ ≤ t} h(p)`` with ``x(p) = max(v − D Lᵀp, 0)`` and
    ``∇h = L x(p)``, Lipschitz with constant ``‖L‖² max D``; its steps are projected onto the ball.
    """
    v = _batched(v)
    B = v.shape[0]
    D = torch.ones_like(v) if metric is None else torch.broadcast_to(metric.to(v), v.shape)
    t = torch.as_tensor(radius, dtype=v.dtype, device=v.device).reshape(-1)
    t = t.expand(B) if t.numel() == 1 else t
    channels = 3 if kind == "tv" else 6
    shape = (B, channels) + tuple(v.shape[1:])
    p = torch.zeros(shape, dtype=v.dtype, device=v.device) if dual_start is None else dual_start.clone()
    if bool((t <= 0).all()) or iterations <= 0:
        p = p if bool((t > 0).all()) else project_dual_ball(p, t)
        x = torch.clamp(v - D * apply_adjoint(kind, p, lateral_weight, axial_weight), min=0)
        return ProxResult(x, p, _duality_gap(v, x, p, t, D, kind, lateral_weight, axial_weight))
    d_max = D.flatten(1).amax(1).clamp(min=torch.finfo(v.dtype).tiny).reshape(-1, 1, 1, 1, 1)
    step = 1.0 / (operator_norm_bound(kind, lateral_weight, axial_weight) * d_max)
    p = project_dual_ball(p, t)
    q, s = p, 1.0
    for _ in range(iterations):
        x = torch.clamp(v - D * apply_adjoint(kind, q, lateral_weight, axial_weight), min=0)
        p_new = project_dual_ball(q + step * apply_operator(kind, x, lateral_weight, axial_weight), t)
        s_new = (1.0 + math.sqrt(1.0 + 4.0 * s * s)) / 2.0
        q = p_new + ((s - 1.0) / s_new) * (p_new - p)
        p, s = p_new, s_new
    x = torch.clamp(v - D * apply_adjoint(kind, p, lateral_weight, axial_weight), min=0)
    return ProxResult(x, p, _duality_gap(v, x, p, t, D, kind, lateral_weight, axial_weight))


def _duality_gap(v, x, p, t, D, kind, lateral_weight, axial_weight) -> torch.Tensor:
    """``P(x) − h(p)`` per volume, where ``x = x(p)``: ``h(p) = ½‖x − v‖²_{D⁻¹} + ⟨L x, p⟩`` (voxels with ``D = 0`` are fixed)."""
    moving = D > 0
    quad = torch.where(moving, (x - v) ** 2 / torch.where(moving, D, torch.ones_like(D)), torch.zeros_like(x))
    quad = 0.5 * quad.flatten(1).sum(1)
    Lx = apply_operator(kind, x, lateral_weight, axial_weight)
    primal = quad + t * torch.linalg.vector_norm(Lx, dim=1).flatten(1).sum(1)
    dual = quad + (Lx * p).flatten(1).sum(1)
    return (primal - dual).clamp(min=0)
