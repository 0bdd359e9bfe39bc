"""Wave-optics light-field PSF simulation (Broxton et al. 2013), differentiable, in torch.

Public API
----------
:class:`OpticsParams`, :func:`load_optics`, :data:`PRESETS` – validated optical parameters.
:func:`simulate_psf` -> :class:`SimulatedPSF` – the PSF ``H`` in the layout of docs/theory.md#layout.
:func:`required_oversampling`, :func:`minimum_oversampling` – the field sampling chosen / allowed.
:func:`estimate_psf_size` – the shape and bytes of ``H`` before it is simulated.

Modules
-------
:mod:`.params` optics and presets; :mod:`.sampling` sampling rules and window sizes;
:mod:`.debye`, :mod:`.microlens`, :mod:`.propagate` the wave optics (:mod:`.hermite` the NIP field's
compiled interpolation); :mod:`.patterns` one depth's
per-class sensor patterns; :mod:`.symmetry` the class symmetries; :mod:`.psf` the assembly
(:func:`simulate_psf`); :mod:`.cache` the on-disk PSF cache; :mod:`.fit` fitting optics to a
measured PSF; :mod:`.phantom` test volumes in voxel units; :mod:`.scenes` physical-unit scenes
(µm) rendered on any voxel grid.
"""
from lfdeconv.simulate.params import CONFIG_DIR, PRESETS, OpticsParams, load_optics
from lfdeconv.simulate.patterns import DIFFERENTIABLE_PARAMETERS
from lfdeconv.simulate.psf import SimulatedPSF, simulate_psf
from lfdeconv.simulate.sampling import (
    NYQUIST_FRACTION,
    PSFSizeEstimate,
    estimate_psf_size,
    minimum_oversampling,
    predicted_support_radius_um,
    required_oversampling,
)

__all__ = [
    "CONFIG_DIR",
    "DIFFERENTIABLE_PARAMETERS",
    "PRESETS",
    "OpticsParams",
    "NYQUIST_FRACTION",
    "PSFSizeEstimate",
    "estimate_psf_size",
    "SimulatedPSF",
    "minimum_oversampling",
    "load_optics",
    "predicted_support_radius_um",
    "required_oversampling",
    "simulate_psf",
]
