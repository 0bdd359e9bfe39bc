"""Is a lattice usable? The limits on a fit, its verdict, and a given lattice measured against a white image.

A fit is judged by two shares (docs/guides/raw-frames.md#is-the-fit-usable has the measurements):

* the residual: RMS distance (px) of the measured lenslet centres from the lattice, over the pitch;
* the rejected share: lenslets measured but left out of the fit (dim, dead or outliers).

A flat white image gives at most 1.7 % and 2 % (the vesicle 0.26 % and 0.6 %, the sea urchin
1.7 % and 0.2 %, rendered white images down to 50 photons per lenslet 1.7 % and 2 %); a light
field taken for a white image gives 6.8 % and 24 % (the vesicle), and a background-subtracted
average with dark dots 7–12 % or 30–46 %.
"""
from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass
from typing import Literal

import numpy as np

from lfdeconv.raw.images import ArrayLike
from lfdeconv.raw.lattice import LensletLattice
from lfdeconv.raw.lattice_fit import LatticeFit, fit_lattice

__all__ = ["MARGINAL_REJECTED_SHARE", "MARGINAL_RESIDUAL_SHARE", "REFUSED_REJECTED_SHARE", "REFUSED_RESIDUAL_SHARE",
           "FitVerdict", "LatticeWarning", "fit_verdict", "given_misfit", "measure_against_white", "require_usable"]

#: A residual above this share of the pitch refuses the lattice: a light field taken for the white
#: image gives 6.8 %, a background-subtracted average with dark dots 7–12 %; a flat white image at
#: most 1.7 % (the sea urchin, and rendered white images with 50 photons per lenslet).
REFUSED_RESIDUAL_SHARE = 0.05
#: More rejected lenslets than this share refuses the lattice: a light field 24 %, a dotted
#: average 30–46 %; a flat white image at most 2 % (a rendering with 10 dead lenslets of 501).
REFUSED_REJECTED_SHARE = 0.20
#: Above this residual share a usable lattice is marginal (a warning): past every white image
#: measured (1.7 %), well short of the light field (6.8 %).
MARGINAL_RESIDUAL_SHARE = 0.025
#: Above this rejected share a usable lattice is marginal: past every white image measured (2 %).
MARGINAL_REJECTED_SHARE = 0.05

_ADVICE = {
    "refused": "is this a flat white (radiometry) image of the lenslet array? A light field, or an average of light "
               "fields with the background subtracted (white with dark dots), is not; check the grid type and the dark level "
               "too",
    "marginal": "the lattice is used, but check that the image is a flat, evenly lit white image and look at the "
                "per-lenslet residual map of the lattice figure",
}


class LatticeWarning(UserWarning):
    """A lattice fit that is usable but marginal (see :data:`MARGINAL_RESIDUAL_SHARE`)."""


@dataclass(frozen=True)
class FitVerdict:
    """What :func:`fit_verdict` says of a lattice.

    level : ``"good"``, ``"marginal"`` (usable, warn) or ``"refused"`` (not usable).
    residual_share : ``residual_px`` over the smaller pitch. rejected_share : rejected over measured lenslets.
    message : the numbers, and what to check where the level is not good.
    """

    level: Literal["good", "marginal", "refused"]
    residual_share: float
    rejected_share: float
    message: str


def fit_verdict(lattice: LensletLattice) -> FitVerdict:
    """Judge a measured lattice by its residual and rejected shares against the limits of this module."""
    pitch = min(lattice.pitch_px)
    residual = lattice.residual_px / pitch
    measured = lattice.n_lenslets + lattice.n_rejected
    rejected = lattice.n_rejected / measured if measured else 1.0
    if residual > REFUSED_RESIDUAL_SHARE or rejected > REFUSED_REJECTED_SHARE:
        level = "refused"
    elif residual > MARGINAL_RESIDUAL_SHARE or rejected > MARGINAL_REJECTED_SHARE:
        level = "marginal"
    else:
        level = "good"
    limits = ((REFUSED_RESIDUAL_SHARE, REFUSED_REJECTED_SHARE) if level == "refused"
              else (MARGINAL_RESIDUAL_SHARE, MARGINAL_REJECTED_SHARE))
    text = (f"residual {lattice.residual_px:.3g} px RMS ({100 * residual:.1f} % of the {pitch:.4g} px pitch), "
            f"{lattice.n_rejected} of {measured} lenslets rejected ({100 * rejected:.1f} %)")
    if level != "good":
        text += (f"; a {level} fit has more than {100 * limits[0]:g} % or {100 * limits[1]:g} %: "
                 + _ADVICE[level])
    return FitVerdict(level, residual, rejected, text)


def given_misfit(measured: LensletLattice) -> str | None:
    """How far a *given* lattice's centres miss a white image's lenslets, where that refuses it; else None.

    ``measured`` is the given lattice as :func:`measure_against_white` returns it (its residual is the RMS
    distance, px, of the image's lenslet centres from the lattice's predicted ones).
    """
    verdict = fit_verdict(measured)
    if verdict.residual_share <= REFUSED_RESIDUAL_SHARE:
        return None
    return (f"its centres are {measured.residual_px:.3g} px RMS ({100 * verdict.residual_share:.1f} % of the pitch, "
            f"refused above {100 * REFUSED_RESIDUAL_SHARE:g} %)")


def require_usable(lattice: LensletLattice, where: str, refused_note: str = "") -> FitVerdict:
    """Refuse a lattice whose verdict is ``refused`` (``ValueError`` naming ``where``, then ``refused_note``); warn
    where it is marginal."""
    verdict = fit_verdict(lattice)
    if verdict.level == "refused":
        raise ValueError(f"{where}: no usable lenslet lattice{refused_note}: {verdict.message}")
    if verdict.level == "marginal":
        warnings.warn(f"{where}: marginal lattice fit: {verdict.message}", LatticeWarning, stacklevel=2)
    return verdict


def measure_against_white(lattice: LensletLattice, white: np.ndarray, dark: ArrayLike = None) -> LatticeFit:
    """A given lattice measured against a white image: its centres against the image's lenslet centres.

    The white image's lenslets are measured as :func:`~lfdeconv.raw.lattice_fit.fit_lattice` does;
    each centre the fit kept is paired with the given lattice's nearest centre.

    Returns a :class:`~lfdeconv.raw.lattice_fit.LatticeFit` whose ``lattice`` is ``lattice`` with
    ``residual_px`` the RMS of those distances (px) and the white image's lenslets counted
    (``n_lenslets`` kept, ``n_rejected``); ``indices`` are the given lattice's nearest sites, so
    ``residuals`` are the distances. Raises ``ValueError`` where the white image has no measurable lattice.
    """
    own = fit_lattice(white, lattice.grid, dark)
    centres = own.centres
    finite = np.isfinite(centres).all(axis=1)
    sites = np.zeros_like(own.indices)
    rel = (centres[finite] - np.asarray(lattice.origin_px)) @ np.linalg.inv(lattice.basis).T
    sites[finite] = np.rint(rel).astype(np.int64)
    used = own.used & finite
    predicted = np.asarray(lattice.origin_px) + sites.astype(np.float64) @ lattice.basis.T
    distance = np.hypot(*(centres[used] - predicted[used]).T)
    rms = float(np.sqrt(np.mean(distance ** 2))) if len(distance) else math.inf
    measured = dataclasses.replace(lattice, residual_px=rms, n_lenslets=int(used.sum()),
                                   n_rejected=int(len(used) - used.sum()))
    return LatticeFit(measured, sites, centres, used)
