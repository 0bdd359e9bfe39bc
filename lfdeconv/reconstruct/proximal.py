"""Poisson reconstruction with a TV or Hessian penalty by a variable-metric proximal-gradient method.

The objective, for one image ``f`` and the exact model ``μ = A g + b`` of the projector (gain in
``A``, background ``b`` in the model), is

    J(g) = Σ (μ − f log μ)  +  λ R(g),   g ≥ 0

with ``R`` the isotropic total variation or the Hessian–Frobenius (second-order) penalty of
:mod:`lfdeconv.reconstruct.penalties`, unsmoothed. Each iteration (Bonettini et al., SIAM J. Optim.
26:891, 2016, "VMILA", with Richardson–Lucy's scaling as the metric, as in their SGP):

1. the gradient of the data term, ``∇ = Aᵀ1 − Aᵀ(f / μ)`` (one back projection);
2. the metric ``D = max(g, δ) / Aᵀ1`` (``δ = 1e-6 · mean g``), so that ``g − D ∇`` is the RL step;
3. ``z = prox^{D}_{λR + ι≥0}(g − D ∇)`` by the fast dual iterations of
   :func:`~lfdeconv.reconstruct.penalties.prox_nonnegative` (warm-started from the last dual);
4. an Armijo line search along ``d = z − g``: ``J(g + θ d) ≤ J(g) + σ θ h`` with
   ``h = ⟨∇, d⟩ + λ (R(z) − R(g))`` and ``θ = 1, β, β², …``. ``A`` is linear, so one forward
   projection of ``z`` serves every trial ``θ``.

So an iteration costs one forward and one back projection, like RL, and the objective never
increases. ``λ = strength · mean(Aᵀ1)`` over the voxels the data see, as in
:mod:`lfdeconv.reconstruct.rl_tv`, so the same ``strength`` means the same MAP problem in both, for any
PSF normalization or data scale; ``strength = 0`` is plain Richardson–Lucy (to rounding).
Data are scaled internally by an exact power of two, as in Richardson–Lucy.
"""
from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field
from typing import Callable, NamedTuple, Optional

import numpy as np
import torch
from torch import nn

from lfdeconv.projector.module import LightFieldProjector
from lfdeconv.reconstruct.data import prepare_image
from lfdeconv.reconstruct.penalties import PENALTIES, PenaltyKind, penalty_value, prox_nonnegative
from lfdeconv.reconstruct.richardson_lucy import ZeroSensitivityWarning, relative_change
from lfdeconv.reconstruct.start import mean_flux_level

__all__ = ["PGHistory", "PGResult", "PoissonProximalGradient"]

Callback = Callable[[int, torch.Tensor, dict], Optional[bool]]


@dataclass
class PGHistory:
    """What a :class:`PoissonProximalGradient` run did (sums over the batch, in the data's units).

    ``objective[k]`` is ``J`` of the estimate at the start of iteration ``k`` (``data_term`` + ``penalty_term``,
    without ``log f!``); ``step[k]`` the accepted ``θ`` (smallest over the batch); ``prox_gap[k]`` the
    inner problem's duality gap (largest over the batch); ``final_objective`` that of the
    returned volume (the gap is relative to ``J``). ``stop_reason``: ``max_iter``, ``rel_tol``, ``time_limit``, ``callback`` or ``no_descent``
    (the line search found no decrease: converged to the inner accuracy).
    """

    objective: list[float] = field(default_factory=list)
    data_term: list[float] = field(default_factory=list)
    penalty_term: list[float] = field(default_factory=list)
    step: list[float] = field(default_factory=list)
    prox_gap: list[float] = field(default_factory=list)
    rel_change: list[float] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)
    final_objective: float = math.nan
    iterations: int = 0
    stop_reason: str = ""
    penalty: str = ""
    strength: float = 0.0
    lam: float = 0.0  # λ in the data's units
    zero_sensitivity_voxels: int = 0
    clamped_pixels: int = 0
    input_dtype: str = ""
    compute_dtype: str = ""

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class PGResult(NamedTuple):
    volume: torch.Tensor  # ([B,] n_z, Y, X), in the data's units
    history: PGHistory


class _Problem(NamedTuple):
    f: torch.Tensor  # (B, Y, X) scaled data
    b: torch.Tensor  # scaled background, broadcastable to f
    scale: torch.Tensor  # (B,) float64 powers of two
    counts: torch.Tensor  # (B,) float64, Σ f in the data's units
    sens: torch.Tensor  # (n_z, Y, X)
    seen: torch.Tensor  # bool
    guard: torch.Tensor  # (B, 1, 1) smallest μ used in ratios
    batched: bool


class PoissonProximalGradient(nn.Module):
    """Poisson MAP reconstruction with a TV or Hessian penalty (module docstring); an ``nn.Module``.

    Parameters
    ----------
    projector : the model ``A g + b``; its dtype is the compute dtype.
    penalty : ``"tv"`` or ``"hessian"``.
    strength : ``λ / mean(Aᵀ1)``, dimensionless, ≥ 0.
    lateral_weight, axial_weight : difference weights (:func:`~lfdeconv.reconstruct.penalties.axis_weights`).
    max_iter, rel_tol, time_limit_s : stopping rules (relative change as Richardson–Lucy's).
    inner_iter : dual iterations of the proximal map per iteration.
    sufficient_decrease, backtrack, max_backtracks : the Armijo line search's ``σ``, ``β`` and tries.
    clamp_negative : set negative data to 0 instead of raising.

    Shapes: image ``(Y, X)`` → volume ``(n_z, V_y, V_x)``; batch ``(B, Y, X)`` → ``(B, n_z, V_y, V_x)``
    (each image its own problem).
    """

    def __init__(self, projector: LightFieldProjector, *, penalty: PenaltyKind = "tv", strength: float = 0.0,
                 lateral_weight: float = 1.0, axial_weight: float = 1.0, max_iter: int = 50, inner_iter: int = 20,
                 rel_tol: float | None = None, time_limit_s: float | None = None, sufficient_decrease: float = 1e-4,
                 backtrack: float = 0.5, max_backtracks: int = 30, clamp_negative: bool = False) -> None:
        super().__init__()
        if not isinstance(projector, LightFieldProjector):
            raise TypeError(f"projector must be a LightFieldProjector, got {type(projector).__name__}")
        if projector.dtype not in (torch.float32, torch.float64):
            raise TypeError(f"the projector is {projector.dtype}; compute in float32 or float64: projector.to(torch.float32)")
        if penalty not in PENALTIES:
            raise ValueError(f"unknown penalty {penalty!r}; choose one of {list(PENALTIES)}")
        for name, value in (("strength", strength), ("lateral_weight", lateral_weight), ("axial_weight", axial_weight)):
            if not (value >= 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be a finite number ≥ 0, got {value}")
        if max_iter < 0 or inner_iter < 1 or max_backtracks < 1:
            raise ValueError(f"need max_iter ≥ 0, inner_iter ≥ 1, max_backtracks ≥ 1; got {max_iter}, {inner_iter}, {max_backtracks}")
        if not (0 < sufficient_decrease < 1 and 0 < backtrack < 1):
            raise ValueError(f"sufficient_decrease and backtrack must lie in (0, 1); got {sufficient_decrease}, {backtrack}")
        self.projector = projector
        self.penalty, self.strength = penalty, float(strength)
        self.lateral_weight, self.axial_weight = float(lateral_weight), float(axial_weight)
        self.max_iter, self.inner_iter = int(max_iter), int(inner_iter)
        self.rel_tol, self.time_limit_s = rel_tol, time_limit_s
        self.sigma, self.beta, self.max_backtracks = float(sufficient_decrease), float(backtrack), int(max_backtracks)
        self.clamp_negative = clamp_negative
        self.history: PGHistory | None = None

    def forward(self, image: torch.Tensor | np.ndarray, init: torch.Tensor | None = None,
                callback: Callback | None = None) -> torch.Tensor:
        """Reconstruct and return the volume; the history is kept in ``self.history``."""
        return self.reconstruct(image, init=init, callback=callback).volume

    # -- pieces ----------------------------------------------------------------------------------
    def _problem(self, image, hist: PGHistory) -> _Problem:
        P = self.projector
        prepared = prepare_image(image, dtype=P.dtype, device=P.device, clamp_negative=self.clamp_negative)
        hist.input_dtype, hist.compute_dtype = prepared.input_dtype, str(P.dtype).replace("torch.", "")
        hist.clamped_pixels = prepared.clamped_pixels
        f = prepared.image
        batched = f.ndim == 3
        f = f if batched else f[None]
        P.check_image_shape(tuple(f.shape[-2:]))
        peaks = f.flatten(1).amax(1).double().cpu()
        scale = torch.tensor([2.0 ** math.floor(math.log2(p)) if p > 0 else 1.0 for p in peaks.tolist()], dtype=torch.float64)
        s = scale.to(device=P.device, dtype=P.dtype).view(-1, 1, 1)
        f_n = f / s
        b_n = torch.zeros((), dtype=P.dtype, device=P.device) if P.background is None else P.background / s
        with torch.no_grad():
            sens = P.sensitivity(tuple(f.shape[-2:]))
        seen = sens > 16 * torch.finfo(sens.dtype).tiny
        hist.zero_sensitivity_voxels = int((~seen).sum())
        if hist.zero_sensitivity_voxels:
            warnings.warn(f"{hist.zero_sensitivity_voxels} voxel(s) are seen by no pixel (zero sensitivity Aᵀ1); they are "
                          "reconstructed as 0", ZeroSensitivityWarning, stacklevel=4)
        guard = (torch.finfo(P.dtype).eps * f_n.amax(dim=(-2, -1), keepdim=True)).clamp(min=torch.finfo(P.dtype).tiny)
        counts = f.double().flatten(1).sum(1).cpu()
        return _Problem(f_n, b_n, scale, counts, sens, seen, guard, batched)

    def _start(self, init, pb: _Problem) -> torch.Tensor:
        P = self.projector
        B = pb.f.shape[0]
        if init is not None:
            g = torch.as_tensor(init, dtype=P.dtype, device=P.device)
            g = g if pb.batched else g[None]
            expected = (B,) + P.volume_shape(pb.f.shape)
            if tuple(g.shape) != expected or not bool(torch.isfinite(g).all()) or bool((g < 0).any()):
                raise ValueError(f"init must be finite, ≥ 0 and of shape {expected if pb.batched else expected[1:]}")
            g = g / pb.scale.to(g).view(-1, 1, 1, 1)
        else:
            b = None if P.background is None else torch.broadcast_to(pb.b, pb.f.shape)
            level = mean_flux_level(pb.f, float(pb.sens.sum(dtype=torch.float64)), b)
            g = level.to(P.dtype).view(B, 1, 1, 1).expand((B,) + tuple(pb.sens.shape)).clone()
        return torch.where(pb.seen, g, torch.zeros_like(g))

    def _data_term(self, mu: torch.Tensor, pb: _Problem) -> torch.Tensor:
        """``Σ (μ − f log μ)`` per image in the scaled units, float64 ``(B,)`` (``+inf`` where μ = 0 < f)."""
        m, d = mu.double(), pb.f.double()
        log_term = d * torch.log(torch.where(d > 0, m, torch.ones_like(m)))
        return (m - log_term).flatten(1).sum(1)

    def _penalty(self, g: torch.Tensor, lam: float) -> torch.Tensor:
        if lam == 0:
            return torch.zeros(g.shape[0], dtype=torch.float64, device=g.device)
        return lam * penalty_value(self.penalty, g, self.lateral_weight, self.axial_weight).double()

    def _line_search(self, g, d, mu, mu_z, grad, J0, pen_g, pen_z, lam, pb) -> tuple[torch.Tensor, torch.Tensor]:
        """The Armijo steps ``θ`` ``(B,)`` and the objective there; ``θ = 0`` where no decrease was found."""
        h = (grad.double() * d.double()).flatten(1).sum(1) + (pen_z - pen_g)
        h = torch.minimum(h, torch.zeros_like(h))
        theta = torch.ones_like(J0)
        accepted = torch.zeros_like(J0, dtype=torch.bool)
        J_new = J0.clone()
        for _ in range(self.max_backtracks):
            t = theta.to(g.dtype).view(-1, 1, 1, 1)
            trial_mu = mu + t[..., 0] * (mu_z - mu)
            J_trial = self._data_term(trial_mu, pb) + (pen_z if bool((theta == 1).all()) else self._penalty(g + t * d, lam))
            ok = ~accepted & torch.isfinite(J_trial) & (J_trial <= J0 + self.sigma * theta * h)
            J_new = torch.where(ok, J_trial, J_new)
            accepted |= ok
            if bool(accepted.all()):
                break
            theta = torch.where(accepted, theta, theta * self.beta)
        return torch.where(accepted, theta, torch.zeros_like(theta)), J_new

    # -- the loop --------------------------------------------------------------------------------
    @torch.no_grad()
    def reconstruct(self, image: torch.Tensor | np.ndarray, init: torch.Tensor | None = None,
                    callback: Callback | None = None) -> PGResult:
        """Run the method on ``image``; ``callback(k, volume, stats)`` may return True to stop."""
        P = self.projector
        hist = PGHistory(penalty=self.penalty, strength=self.strength, stop_reason="max_iter")
        pb = self._problem(image, hist)
        lam = self.strength * float(pb.sens[pb.seen].double().mean()) if bool(pb.seen.any()) else 0.0
        hist.lam = lam
        g = self._start(init, pb)
        mu = P.forward_project(g, tuple(pb.f.shape[-2:])) + pb.b
        pen_g = self._penalty(g, lam)
        J = self._data_term(mu, pb) + pen_g
        dual = None
        t0 = time.perf_counter()
        for k in range(self.max_iter):
            self._record_objective(hist, J, pen_g, pb)
            grad = pb.sens - P.back_project(pb.f / torch.maximum(mu, pb.guard))
            floor = 1e-6 * g.flatten(1).mean(1).view(-1, 1, 1, 1)
            metric = torch.where(pb.seen, torch.maximum(g, floor) / torch.where(pb.seen, pb.sens, torch.ones_like(pb.sens)),
                                 torch.zeros_like(g))
            v = g - metric * grad
            if lam > 0:
                prox = prox_nonnegative(v, lam, self.penalty, metric=metric, lateral_weight=self.lateral_weight,
                                        axial_weight=self.axial_weight, iterations=self.inner_iter, dual_start=dual)
                z, dual = prox.x, prox.dual
                hist.prox_gap.append(float((prox.gap.double() / J.abs().clamp(min=1e-300)).max()))
            else:
                z = v.clamp(min=0)
                hist.prox_gap.append(0.0)
            mu_z = P.forward_project(z, tuple(pb.f.shape[-2:])) + pb.b
            pen_z = self._penalty(z, lam)
            theta, J_new = self._line_search(g, z - g, mu, mu_z, grad, J, pen_g, pen_z, lam, pb)
            t = theta.to(g.dtype).view(-1, 1, 1, 1)
            g_new = torch.where(t == 1, z, g + t * (z - g))
            mu = torch.where(t[..., 0] == 1, mu_z, mu + t[..., 0] * (mu_z - mu))
            pen_g = torch.where(theta == 1, pen_z, self._penalty(g_new, lam)) if lam > 0 else pen_g
            rel = float(relative_change(g_new, g).max()) if g.numel() else 0.0
            g, J = g_new, J_new
            hist.step.append(float(theta.min()))
            hist.rel_change.append(rel)
            hist.seconds.append(time.perf_counter() - t0)
            hist.iterations = k + 1
            reason = self._stop_reason(k, g, pb, theta, rel, hist, callback)
            if reason:
                hist.stop_reason = reason
                break
        hist.final_objective = float(self._in_data_units(J, pen_g, pb)[0])
        self.history = hist
        volume = g * pb.scale.to(g).view(-1, 1, 1, 1)
        return PGResult(volume if pb.batched else volume[0], hist)

    def _in_data_units(self, J: torch.Tensor, pen: torch.Tensor, pb: _Problem) -> tuple[float, float]:
        """``(J, λR)`` summed over the batch in the data's units: ``J = s·J_scaled − log(s)·Σf``."""
        s = pb.scale.to(J.device)
        total = s * J - torch.log(s) * pb.counts.to(J.device)
        return float(total.sum()), float((s * pen).sum())

    def _record_objective(self, hist: PGHistory, J: torch.Tensor, pen: torch.Tensor, pb: _Problem) -> None:
        total, penalty = self._in_data_units(J, pen, pb)
        hist.objective.append(total)
        hist.penalty_term.append(penalty)
        hist.data_term.append(total - penalty)

    def _stop_reason(self, k, g, pb, theta, rel, hist, callback) -> str:
        if callback is not None:
            stats = {"objective": hist.objective[-1], "rel_change": rel, "step": hist.step[-1], "seconds": hist.seconds[-1]}
            volume = g * pb.scale.to(g).view(-1, 1, 1, 1)
            if callback(k, volume if pb.batched else volume[0], stats):
                return "callback"
        if not bool(torch.isfinite(g).all()):
            raise FloatingPointError(f"non-finite values appeared at iteration {k}; this is a bug, please report it")
        if bool((theta == 0).all()):
            return "no_descent"
        if self.rel_tol is not None and rel < self.rel_tol:
            return "rel_tol"
        if self.time_limit_s is not None and hist.seconds[-1] >= self.time_limit_s:
            return "time_limit"
        return ""
