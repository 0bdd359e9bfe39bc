"""Old home of the lenslet lattice, its fit and the rectification (kept for callers not yet moved).

The names live in :mod:`lfdeconv.raw.lattice` (the model), :mod:`lfdeconv.raw.lattice_fit`
(:func:`find_lattice`), :mod:`lfdeconv.raw.rectification` and :mod:`lfdeconv.raw.white`; import them from
there or from :mod:`lfdeconv.raw`.
"""
from lfdeconv.raw.lattice import LensletLattice
from lfdeconv.raw.lattice_fit import MIN_PEAK_CONTRAST, MIN_PITCH_PX, find_lattice
from lfdeconv.raw.rectification import DEFAULT_ORDER, FLAT_FLOOR, Rectification, plan_rectification, rectified_flat, rectify
from lfdeconv.raw.white import render_white_image

__all__ = [
    "DEFAULT_ORDER",
    "FLAT_FLOOR",
    "LensletLattice",
    "MIN_PEAK_CONTRAST",
    "MIN_PITCH_PX",
    "Rectification",
    "find_lattice",
    "plan_rectification",
    "rectified_flat",
    "rectify",
    "render_white_image",
]
