"""The mean-flux start, shared by every reconstruction method.

The *mean flux* of an image ``f`` under the model ``f = A g + b`` is the constant volume level

    s = Σ (f − b) / Σ Aᵀ1

whose projection holds as many counts as the data above the background. Richardson–Lucy starts
from it; the gradient method starts from it and measures its volume in units of it. Where the
background accounts for (nearly) all counts, ``Σ (f − b)`` is floored at
:data:`MEAN_FLUX_FLOOR` ``· Σ f``, so that the start stays positive wherever there are counts.
"""
from __future__ import annotations

import torch

from lfdeconv.projector.module import LightFieldProjector

#: Fraction of the counts ``Σ f`` that the counts above the background are floored at.
MEAN_FLUX_FLOOR = 0.01

__all__ = ["MEAN_FLUX_FLOOR", "mean_flux", "mean_flux_level"]


def mean_flux_level(image: torch.Tensor, sensitivity_total: float, background: torch.Tensor | None = None) -> torch.Tensor:
    """The mean flux ``s`` of each image, ``(B,)`` float64 (pure kernel of :func:`mean_flux`).

    Parameters
    ----------
    image : ``(B, Y, X)``, counts (any real dtype; summed in float64).
    sensitivity_total : ``Σ Aᵀ1`` over the volume of one image, > 0.
    background : None or a tensor broadcastable to ``image`` (a scalar, ``(Y, X)``, ``(B, 1, 1)``), in counts.

    An all-zero image has ``s = 0``.
    """
    if not sensitivity_total > 0:
        raise ValueError("the PSF sees no voxel of this image (Σ Hᵀ1 = 0); check the PSF, the gain and the image size")
    counts = image.to(torch.float64).flatten(1).sum(1)
    above = counts
    if background is not None:
        b = torch.broadcast_to(background.to(torch.float64), image.shape)
        above = counts - b.flatten(1).sum(1)
    return torch.maximum(above, MEAN_FLUX_FLOOR * counts) / sensitivity_total


def mean_flux(projector: LightFieldProjector, image: torch.Tensor, *, sensitivity: torch.Tensor | None = None) -> torch.Tensor:
    """The mean flux ``s = Σ (f − b) / Σ Aᵀ1`` per image, shape ``(B,)`` float64 (``B = 1`` unbatched).

    Parameters
    ----------
    projector : the model ``f = A g + b`` (its background is ``b``).
    image : ``(Y, X)`` or ``(B, Y, X)``, in counts.
    sensitivity : ``Aᵀ1`` for this image shape, ``(n_z, Y, X)``, if already computed.
    """
    f = image if image.ndim == 3 else image[None]
    projector.check_image_shape(f.shape)
    if sensitivity is None:
        with torch.no_grad():
            sensitivity = projector.sensitivity(tuple(f.shape[-2:]))
    return mean_flux_level(f, float(sensitivity.sum(dtype=torch.float64)), projector.background)
