"""Regularizers for gradient-based reconstruction, as pure functions of a volume, and their config.

Every function takes a volume ``(n_z, Y, X)`` or a batch ``(B, n_z, Y, X)`` and returns the
penalty summed over all voxels (one scalar), or one value per volume with ``per_volume=True``
(shape ``(B,)``). They are differentiable with torch autograd and do not change the volume.

Differences are forward differences inside the volume (Neumann boundary: nothing is penalised
across the volume's edges), so a constant volume has zero total variation.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch

TVKind = Literal["isotropic", "anisotropic"]

__all__ = ["RegularizerConfig", "TVKind", "finite_differences", "l1_norm", "regularization_terms", "total_variation"]


def _batched(volume: torch.Tensor) -> torch.Tensor:
    if not isinstance(volume, torch.Tensor):
        raise TypeError(f"volume must be a torch.Tensor, got {type(volume).__name__}")
    if volume.ndim == 3:
        return volume[None]
    if volume.ndim == 4:
        return volume
    raise ValueError(f"volume must be (n_z, Y, X) or (B, n_z, Y, X); got {volume.ndim}-D shape {tuple(volume.shape)}")


def _reduce(per_voxel: torch.Tensor, per_volume: bool) -> torch.Tensor:
    """Sum a ``(B, ...)`` tensor to a scalar, or to ``(B,)`` with ``per_volume``."""
    return per_voxel.flatten(1).sum(1) if per_volume else per_voxel.sum()


def finite_differences(volume: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Forward differences ``(d_z, d_y, d_x)`` of a volume, each the shape of the (batched) volume.

    ``d_z[..., k, y, x] = g[k+1, y, x] − g[k, y, x]`` and 0 on the last plane (likewise for ``y``
    and ``x``), so all three share the volume's grid and can be combined voxel by voxel.

    Returns tensors of shape ``(B, n_z, Y, X)`` (``B = 1`` for an unbatched volume).
    """
    g = _batched(volume)
    zero_pad = [torch.zeros_like(g.narrow(axis, 0, 1)) for axis in (1, 2, 3)]
    d_z = torch.cat([g[:, 1:] - g[:, :-1], zero_pad[0]], dim=1)
    d_y = torch.cat([g[:, :, 1:] - g[:, :, :-1], zero_pad[1]], dim=2)
    d_x = torch.cat([g[:, :, :, 1:] - g[:, :, :, :-1], zero_pad[2]], dim=3)
    return d_z, d_y, d_x


def total_variation(
    volume: torch.Tensor,
    *,
    kind: TVKind = "isotropic",
    lateral_weight: float = 1.0,
    axial_weight: float = 1.0,
    smoothing: float = 0.0,
    per_volume: bool = False,
) -> torch.Tensor:
    """3-D total variation of a volume, in the volume's units times voxels.

    Parameters
    ----------
    volume : tensor ``(n_z, Y, X)`` or ``(B, n_z, Y, X)``
    kind : ``"isotropic"`` gives ``Σ √(w_a² d_z² + w_l² d_y² + w_l² d_x²)``; ``"anisotropic"``
        gives ``Σ (w_a |d_z| + w_l |d_y| + w_l |d_x|)``.
    lateral_weight, axial_weight : ``w_l`` and ``w_a``, weights (≥ 0) of the lateral (y, x) and
        axial (z) differences. Depth planes are often much farther apart than lateral voxels;
        a smaller ``axial_weight`` penalises changes along z less.
    smoothing : ``ε ≥ 0`` in the volume's units. With ``ε > 0`` the isotropic norm becomes
        ``√(|∇g|² + ε²) − ε`` (differentiable everywhere, still 0 for a constant volume) and the
        anisotropic ``|d|`` becomes ``√(d² + ε²) − ε``. With ``ε = 0`` the subgradient 0 is used at
        zero differences.
    per_volume : return ``(B,)`` instead of the sum over the batch.

    Returns
    -------
    tensor, scalar or ``(B,)``, in the volume's dtype.
    """
    if lateral_weight < 0 or axial_weight < 0:
        raise ValueError(f"TV weights must be ≥ 0; got lateral_weight={lateral_weight}, axial_weight={axial_weight}")
    if smoothing < 0:
        raise ValueError(f"smoothing must be ≥ 0, got {smoothing}")
    d_z, d_y, d_x = finite_differences(volume)
    d_z, d_y, d_x = axial_weight * d_z, lateral_weight * d_y, lateral_weight * d_x
    if kind == "isotropic":
        stacked = torch.stack([d_z, d_y, d_x], dim=0)
        if smoothing > 0:
            per_voxel = torch.sqrt((stacked**2).sum(0) + smoothing**2) - smoothing
        else:
            # vector_norm's gradient at 0 is 0 (a subgradient), where sqrt(sum of squares) gives NaN
            per_voxel = torch.linalg.vector_norm(stacked, dim=0)
    elif kind == "anisotropic":
        if smoothing > 0:
            per_voxel = sum(torch.sqrt(d**2 + smoothing**2) - smoothing for d in (d_z, d_y, d_x))
        else:
            per_voxel = d_z.abs() + d_y.abs() + d_x.abs()
    else:
        raise ValueError(f"unknown TV kind {kind!r}; choose 'isotropic' or 'anisotropic'")
    return _reduce(per_voxel, per_volume)


def l1_norm(volume: torch.Tensor, *, per_volume: bool = False) -> torch.Tensor:
    """``Σ |g|`` over all voxels (for a nonnegative volume, its total intensity): a sparsity prior."""
    return _reduce(_batched(volume).abs(), per_volume)


@dataclass(frozen=True)
class RegularizerConfig:
    """Weights of the regularizers added to the data term (0 switches a term off).

    Attributes
    ----------
    tv : weight of the total variation (:func:`total_variation`).
    tv_kind : ``"isotropic"`` or ``"anisotropic"``.
    tv_lateral, tv_axial : lateral and axial difference weights inside the TV.
    tv_smoothing : the TV's ``ε`` (in the units the penalty is evaluated in).
    l1 : weight of the L1 norm (:func:`l1_norm`).

    :class:`lfdeconv.reconstruct.gradient.GradientReconstruction` evaluates the penalties on the
    volume divided by its reference scale (the mean flux) and averaged over voxels, so these
    weights do not depend on the units of the data or the PSF.
    """

    tv: float = 0.0
    tv_kind: TVKind = "isotropic"
    tv_lateral: float = 1.0
    tv_axial: float = 1.0
    tv_smoothing: float = 0.0
    l1: float = 0.0

    def __post_init__(self) -> None:
        for name in ("tv", "tv_lateral", "tv_axial", "tv_smoothing", "l1"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value >= 0 and value == value and value != float("inf")):
                raise ValueError(f"{name} must be a finite number ≥ 0, got {value!r}")
        if self.tv_kind not in ("isotropic", "anisotropic"):
            raise ValueError(f"tv_kind must be 'isotropic' or 'anisotropic', got {self.tv_kind!r}")

    @property
    def active(self) -> bool:
        """Whether any term has a nonzero weight."""
        return self.tv > 0 or self.l1 > 0


def regularization_terms(
    volume: torch.Tensor, config: RegularizerConfig, *, per_volume: bool = False
) -> dict[str, torch.Tensor]:
    """The weighted penalties of ``config`` that are switched on, by name (``"tv"``, ``"l1"``).

    Each value is ``weight · penalty(volume)``: a scalar, or ``(B,)`` with ``per_volume``. An
    empty dict when every weight is 0 (so weight 0 costs nothing and changes nothing).
    """
    terms: dict[str, torch.Tensor] = {}
    if config.tv > 0:
        terms["tv"] = config.tv * total_variation(
            volume,
            kind=config.tv_kind,
            lateral_weight=config.tv_lateral,
            axial_weight=config.tv_axial,
            smoothing=config.tv_smoothing,
            per_volume=per_volume,
        )
    if config.l1 > 0:
        terms["l1"] = config.l1 * l1_norm(volume, per_volume=per_volume)
    return terms
