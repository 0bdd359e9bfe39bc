"""Wave-optics light-field PSF simulation (Broxton et al. 2013), differentiable, in torch.

Public API
----------
:class:`OpticsParams`, :func:`load_optics`, :data:`PRESETS` – validated optical parameters.
:func:`simulate_psf` -> :class:`SimulatedPSF` – the PSF ``H`` in the SPEC layout.
:func:`required_oversampling` – the field sampling the simulator chooses.
"""
from .params import CONFIG_DIR, PRESETS, OpticsParams, load_optics
from .psf import (
    DIFFERENTIABLE_PARAMETERS,
    SimulatedPSF,
    predicted_support_radius_um,
    required_oversampling,
    simulate_psf,
)

__all__ = [
    "CONFIG_DIR",
    "DIFFERENTIABLE_PARAMETERS",
    "PRESETS",
    "OpticsParams",
    "SimulatedPSF",
    "load_optics",
    "predicted_support_radius_um",
    "required_oversampling",
    "simulate_psf",
]
