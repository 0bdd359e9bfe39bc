"""Raw camera frames: the lenslet lattice and its fit, rectification, the sensor model, synthetic white images.

=====================================  ==============================================================
:mod:`lfdeconv.raw.lattice`            :class:`LensletLattice`: the lattice model, its geometry, YAML
:mod:`lfdeconv.raw.lattice_fit`        :func:`find_lattice`, :func:`fit_lattice`: the lattice of a white image
:mod:`lfdeconv.raw.lattice_check`      :func:`fit_verdict`: is a lattice usable; a given lattice against a white image
:mod:`lfdeconv.raw.rectification`      :func:`plan_rectification`, :func:`rectify`, :func:`rectified_flat`
:mod:`lfdeconv.raw.white`              :func:`render_white_image`: synthetic white images
:mod:`lfdeconv.raw.sensor`             sensor gain, background, :func:`prepare_raw`, :func:`rectify_frame`
:mod:`lfdeconv.raw.images`             input checks shared by the fit and the rectification
=====================================  ==============================================================
"""
from lfdeconv.raw import images, lattice, lattice_check, lattice_fit, rectification, sensor, white
from lfdeconv.raw.lattice import LensletLattice, lattice_from_mapping
from lfdeconv.raw.lattice_check import FitVerdict, LatticeWarning, fit_verdict, measure_against_white
from lfdeconv.raw.lattice_fit import LatticeFit, find_lattice, fit_lattice
from lfdeconv.raw.rectification import DEFAULT_ORDER, Rectification, plan_rectification, rectified_flat, rectify
from lfdeconv.raw.sensor import RawPreparation, prepare_raw, rectify_frame
from lfdeconv.raw.white import render_white_image

__all__ = [
    "DEFAULT_ORDER", "FitVerdict", "LatticeFit", "LatticeWarning", "LensletLattice", "RawPreparation", "Rectification",
    "find_lattice", "fit_lattice", "fit_verdict", "lattice_from_mapping", "measure_against_white", "plan_rectification",
    "prepare_raw", "rectified_flat", "rectify", "rectify_frame", "render_white_image",
    "images", "lattice", "lattice_check", "lattice_fit", "rectification", "sensor", "white",
]
