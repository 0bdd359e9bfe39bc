"""Wave-optics light-field PSF simulation (Broxton et al. 2013), differentiable, in torch.

Public API
----------
:class:`OpticsParams`, :func:`load_optics`, :data:`PRESETS` – validated optical parameters.
:func:`simulate_psf` -> :class:`SimulatedPSF` – the PSF ``H`` in the SPEC layout.
:func:`required_oversampling`, :func:`minimum_oversampling` – the field sampling chosen / allowed.
"""
from lfdeconv.simulate.params import CONFIG_DIR, PRESETS, OpticsParams, load_optics
from lfdeconv.simulate.psf import (
    DIFFERENTIABLE_PARAMETERS,
    NYQUIST_FRACTION,
    SimulatedPSF,
    minimum_oversampling,
    predicted_support_radius_um,
    required_oversampling,
    simulate_psf,
)

__all__ = [
    "CONFIG_DIR",
    "DIFFERENTIABLE_PARAMETERS",
    "PRESETS",
    "OpticsParams",
    "NYQUIST_FRACTION",
    "SimulatedPSF",
    "minimum_oversampling",
    "load_optics",
    "predicted_support_radius_um",
    "required_oversampling",
    "simulate_psf",
]
