"""lfdeconv: exact, fast 3D light-field deconvolution in PyTorch.

The public API is this one import::

    import lfdeconv
    Ht = lfdeconv.transpose_psf(H)                 # exact transposed PSF, by index mapping
    P = lfdeconv.LightFieldProjector(H)            # f = H g + b and its exact adjoint
"""
__version__ = "0.1.0"

from lfdeconv.projector.projection import back_project, forward_project
from lfdeconv.projector.weights import polyphase_weight
from lfdeconv.transpose.mapping import (
    CompatibilityWarning,
    TransposeIndex,
    prevedel_dropped_mass,
    transpose_index,
    transpose_psf,
    transpose_psf_by_depth,
)
from lfdeconv.projector.module import LightFieldProjector
from lfdeconv.reconstruct import (
    GradientReconstruction,
    NonFiniteError,
    RegularizerConfig,
    RichardsonLucy,
    reconstruct_gradient,
)
from lfdeconv.projector.scene import Scene
from lfdeconv import io, simulate
from lfdeconv import config
from lfdeconv import raw  # noqa: E402  (subpackages: lfdeconv.io.read_psf, lfdeconv.config.load_config, ...)
from lfdeconv.simulate.fit import FitResult, fit_psf
from lfdeconv.simulate import PRESETS, OpticsParams, SimulatedPSF, load_optics, simulate_psf
from lfdeconv.core.psf import PSF_AXES, PSFShape, pad_kernel_to_odd, validate_psf

__all__ = [
    "config",
    "io",
    "raw",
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


def __getattr__(name: str) -> object:
    """``lfdeconv.lenslets``, the former module of the lattice and the rectification: now :mod:`lfdeconv.raw`."""
    if name == "lenslets":
        import warnings

        warnings.warn("lfdeconv.lenslets is now lfdeconv.raw", DeprecationWarning, stacklevel=2)
        return raw
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
