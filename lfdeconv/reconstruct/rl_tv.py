"""Richardson–Lucy with total variation (Dey et al., Microsc. Res. Tech. 69:260, 2006).

The one-step-late MAP update for ``NLL(H g + b, f) + λ TV_ε(g)`` is

    g ← g · Hᵀ( f / (H g + b) ) / ( Hᵀ1 + λ ∇TV_ε(g) ),   ∇TV_ε(g) = −div( W²∇g / |W∇g|_ε )

with the exact ``H`` and ``Hᵀ`` of the projector (gain included), the background in the model and
the weighted forward differences of :mod:`lfdeconv.reconstruct.penalties` (``W``: lateral and axial
weights, :func:`~lfdeconv.reconstruct.penalties.axis_weights` for anisotropic voxels).

* ``λ = strength · mean(Hᵀ1)`` over the voxels the data see: ``strength`` is dimensionless, the same
  for any PSF normalization or data scale (``∇TV_ε`` does not change when ``g`` and ``ε`` scale together).
* ``ε = smoothing · mean(g)`` per volume, so the smoothing follows the estimate's level, never a fixed
  number in the data's units.
* The denominator is kept ≥ ``min_denominator · Hᵀ1`` (one-step-late updates diverge where it nears
  0 or turns negative): where ``λ ∇TV`` would take it lower, λ is lowered for that voxel so that it
  stays there. The clamped voxels are counted in ``history.penalty``.
* Voxels no pixel sees stay 0 (their inverse denominator is 0), as in plain RL.
* ``strength = 0`` gives plain Richardson–Lucy bit for bit.
"""
from __future__ import annotations

import torch

from lfdeconv.projector.module import LightFieldProjector
from lfdeconv.reconstruct.penalties import penalty_gradient
from lfdeconv.reconstruct.richardson_lucy import RichardsonLucy

__all__ = ["RichardsonLucyTV", "TVPenalty"]


class TVPenalty:
    """The TV term of RL-TV, an :class:`~lfdeconv.reconstruct.richardson_lucy.RLPenalty` for ``RichardsonLucy(penalty=...)``.

    Parameters
    ----------
    strength : ``λ / mean(Hᵀ1)``, dimensionless, ≥ 0 (typically 1e-4 … 1e-1).
    lateral_weight, axial_weight : difference weights ``w_l``, ``w_a`` (≥ 0).
    smoothing : ``ε / mean(g)`` (> 0), the TV's smoothing relative to the estimate's mean.
    min_denominator : the smallest denominator allowed, as a fraction of ``Hᵀ1`` (0 < · ≤ 1).
    """

    def __init__(self, strength: float, *, lateral_weight: float = 1.0, axial_weight: float = 1.0,
                 smoothing: float = 1e-3, min_denominator: float = 0.1) -> None:
        for name, value in (("strength", strength), ("lateral_weight", lateral_weight), ("axial_weight", axial_weight)):
            if not (value >= 0 and value < float("inf")):
                raise ValueError(f"{name} must be a finite number ≥ 0, got {value}")
        if not smoothing > 0:
            raise ValueError(f"smoothing must be > 0 (relative to the estimate's mean), got {smoothing}")
        if not 0 < min_denominator <= 1:
            raise ValueError(f"min_denominator is a fraction of the sensitivity in (0, 1], got {min_denominator}")
        self.strength = float(strength)
        self.lateral_weight, self.axial_weight = float(lateral_weight), float(axial_weight)
        self.smoothing = float(smoothing)
        self.min_denominator = float(min_denominator)
        self.clamped_voxels: list[int] = []

    def inverse_denominator(self, g: torch.Tensor, sensitivity: torch.Tensor, seen: torch.Tensor) -> torch.Tensor:
        """``1 / max(Hᵀ1 + λ ∇TV_ε(g), min_denominator · Hᵀ1)`` where seen, else 0; ``(B, n_z, Y, X)``."""
        if self.strength == 0:
            inverse = torch.where(seen, 1.0 / torch.where(seen, sensitivity, torch.ones_like(sensitivity)), torch.zeros_like(sensitivity))
            self.clamped_voxels.append(0)
            return inverse.expand_as(g)
        lam = self.strength * float(sensitivity[seen].double().mean()) if bool(seen.any()) else 0.0
        eps = (self.smoothing * g.double().flatten(1).mean(1)).clamp(min=torch.finfo(g.dtype).tiny).to(g.dtype)
        tv_grad = penalty_gradient("tv", g, eps, self.lateral_weight, self.axial_weight)
        denominator = sensitivity + lam * tv_grad
        floor = self.min_denominator * sensitivity
        low = denominator < floor
        self.clamped_voxels.append(int((low & seen).sum()))
        denominator = torch.where(low, floor.expand_as(denominator), denominator)
        return torch.where(seen, 1.0 / torch.where(seen, denominator, torch.ones_like(denominator)), torch.zeros_like(denominator))

    def summary(self) -> dict:
        """The settings, and how many voxels had their denominator clamped at each iteration."""
        return {"penalty": "tv", "strength": self.strength, "lateral_weight": self.lateral_weight,
                "axial_weight": self.axial_weight, "smoothing": self.smoothing, "min_denominator": self.min_denominator,
                "clamped_voxels": list(self.clamped_voxels)}


class RichardsonLucyTV(RichardsonLucy):
    """:class:`RichardsonLucy` with a :class:`TVPenalty` (RL-TV); the other options as RichardsonLucy's.

    ``RichardsonLucyTV(P, strength=0.01, axial_weight=0.5, max_iter=50)(image)`` → volume.
    """

    def __init__(self, projector: LightFieldProjector, *, strength: float, lateral_weight: float = 1.0,
                 axial_weight: float = 1.0, smoothing: float = 1e-3, min_denominator: float = 0.1,
                 **options: object) -> None:
        tv = TVPenalty(strength, lateral_weight=lateral_weight, axial_weight=axial_weight, smoothing=smoothing,
                       min_denominator=min_denominator)
        super().__init__(projector, penalty=tv, **options)  # type: ignore[arg-type]
        self.tv = tv

    def reconstruct(self, image, init=None, callback=None):  # type: ignore[override]
        """As :meth:`RichardsonLucy.reconstruct`; ``history.penalty`` records this run's clamped voxels."""
        self.tv.clamped_voxels = []
        return super().reconstruct(image, init=init, callback=callback)
