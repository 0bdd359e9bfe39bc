"""How many voxels per lenslet each depth needs: the light field's own lateral sampling at that depth.

A point at depth ``z`` blurs on the native image plane into a disc that ``K(z) = max(1, 2 |z| tan θ / p)``
lenslets per axis sample (``p`` the lenslet pitch in the sample, ``θ = asin(NA / n)``), so the light
field's lateral sampling period there is ``w(z) = p / K(z)``
(:func:`lfdeconv.reconstruct.antialias.sampling_period_um`): the pitch at and near the native plane,
finer away from it. A grid of ``s`` voxels per lenslet has voxels of ``p / s``; it resolves what the
light field samples when ``p / s ≤ w(z)``, that is ``s ≥ K(z)``. :func:`adaptive_voxels` picks

    s(z) = min(N, max(minimum, ⌈oversample · K(z)⌉))

per depth (``N`` pixels per lenslet: a grid finer than the pixels adds nothing). These are the
groups of :class:`lfdeconv.projector.adaptive.AdaptiveGridProjector`.
"""
from __future__ import annotations

import math
from typing import Sequence

from lfdeconv.reconstruct.antialias import sampling_period_um
from lfdeconv.simulate.params import OpticsParams, load_optics

__all__ = ["ADAPTIVE_MINIMUM", "ADAPTIVE_OVERSAMPLE", "adaptive_voxels", "lenslets_sampling"]

#: The defaults of ``scene.voxels_per_lenslet: adaptive``: the fewest voxels per lenslet of any depth ...
ADAPTIVE_MINIMUM = 2
#: ... and voxels per sampling period ``w(z)``.
ADAPTIVE_OVERSAMPLE = 1.0


def lenslets_sampling(optics: OpticsParams, depths_um: Sequence[float]) -> list[float]:
    """``K(z) = p / w(z)``: lenslets per axis that sample a point at each depth (µm), ≥ 1 (columns' pitch)."""
    optics = load_optics(optics)
    pitch = optics.period[1] * optics.voxel_pitch_um[1]
    return [pitch / w for w in sampling_period_um(depths_um, pitch, optics.na, optics.immersion_index)]


def adaptive_voxels(optics: OpticsParams, depths_um: Sequence[float], *, minimum: int = ADAPTIVE_MINIMUM,
                    oversample: float = ADAPTIVE_OVERSAMPLE) -> list[int]:
    """``s(z) = min(N, max(minimum, ⌈oversample · K(z)⌉))`` voxels per lenslet (columns) for each depth (µm).

    ``N`` is the optics' pixels per lenslet (columns; on a hexagonal cell each ``s`` becomes square
    voxels, :func:`lfdeconv.core.voxel_grid.hex_voxels`). ``minimum`` ≥ 1 and ``oversample`` > 0.
    """
    optics = load_optics(optics)
    if isinstance(minimum, bool) or int(minimum) != minimum or minimum < 1:
        raise ValueError(f"minimum: a whole number of voxels per lenslet ≥ 1, got {minimum!r}")
    if not (oversample > 0 and math.isfinite(oversample)):
        raise ValueError(f"oversample: a number > 0 of voxels per sampling period, got {oversample!r}")
    N = optics.period[1]
    # a hair below the product, so that K = 2.0000000001 from rounding gives 2, not 3
    return [min(N, max(int(minimum), math.ceil(oversample * k * (1 - 1e-9))))
            for k in lenslets_sampling(optics, depths_um)]
