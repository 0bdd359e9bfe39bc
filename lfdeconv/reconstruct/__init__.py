"""Reconstruction algorithms: Richardson–Lucy and gradient-based, as nn.Modules."""
from lfdeconv.reconstruct.data import PreparedImage, prepare_image
from lfdeconv.reconstruct.gradient import (
    GradientHistory,
    GradientReconstruction,
    NonFiniteError,
    Objective,
    make_optimizer,
    reconstruct_gradient,
)
from lfdeconv.reconstruct.losses import least_squares, poisson_nll
from lfdeconv.reconstruct.regularizers import RegularizerConfig, l1_norm, regularization_terms, total_variation
from lfdeconv.reconstruct.richardson_lucy import (
    RichardsonLucy,
    RLHistory,
    RLResult,
    ZeroSensitivityWarning,
    biggs_andrews_alpha,
    relative_change,
)
from lfdeconv.reconstruct.start import MEAN_FLUX_FLOOR, mean_flux

__all__ = [
    "GradientHistory",
    "GradientReconstruction",
    "MEAN_FLUX_FLOOR",
    "NonFiniteError",
    "Objective",
    "PreparedImage",
    "RLHistory",
    "RLResult",
    "RegularizerConfig",
    "RichardsonLucy",
    "ZeroSensitivityWarning",
    "biggs_andrews_alpha",
    "l1_norm",
    "least_squares",
    "make_optimizer",
    "mean_flux",
    "poisson_nll",
    "prepare_image",
    "reconstruct_gradient",
    "regularization_terms",
    "relative_change",
    "total_variation",
]


def __getattr__(name: str) -> object:
    """Deprecated names: ``FitHistory`` (now :class:`GradientHistory`) warns and forwards."""
    if name == "FitHistory":
        from lfdeconv.reconstruct import gradient

        return gradient.__getattr__(name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
