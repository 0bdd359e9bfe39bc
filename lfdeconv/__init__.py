"""lfdeconv: exact, fast 3D light-field deconvolution in PyTorch.

The public API is this one import::

    import lfdeconv
    Ht = lfdeconv.transpose_psf(H)                 # exact transposed PSF, by index mapping
    P = lfdeconv.LightFieldProjector(H)            # f = H g + b and its exact adjoint
"""
from ._version import __version__
from .functional import back_project, forward_project, polyphase_weight
from .mapping import (
    CompatibilityWarning,
    TransposeIndex,
    prevedel_dropped_mass,
    transpose_index,
    transpose_psf,
    transpose_psf_by_depth,
)
from .projector import LightFieldProjector
from .reconstruct import (
    GradientReconstruction,
    NonFiniteError,
    RegularizerConfig,
    RichardsonLucy,
    reconstruct_gradient,
)
from .scene import Scene
from . import config, io, lenslets, simulate  # noqa: E402  (subpackages: lfdeconv.io.read_psf, lfdeconv.config.load_config, ...)
from .calibrate import FitResult, fit_psf
from .simulate import PRESETS, OpticsParams, SimulatedPSF, load_optics, simulate_psf
from .psf import PSF_AXES, PSFShape, pad_kernel_to_odd, validate_psf

__all__ = [
    "config",
    "io",
    "lenslets",
    "simulate",
    "FitResult",
    "OpticsParams",
    "PRESETS",
    "SimulatedPSF",
    "fit_psf",
    "load_optics",
    "simulate_psf",
    "__version__",
    "PSF_AXES",
    "PSFShape",
    "CompatibilityWarning",
    "GradientReconstruction",
    "LightFieldProjector",
    "NonFiniteError",
    "RegularizerConfig",
    "RichardsonLucy",
    "Scene",
    "TransposeIndex",
    "back_project",
    "forward_project",
    "pad_kernel_to_odd",
    "polyphase_weight",
    "prevedel_dropped_mass",
    "reconstruct_gradient",
    "transpose_index",
    "transpose_psf",
    "transpose_psf_by_depth",
    "validate_psf",
]
