"""Reconstruction algorithms: Richardson–Lucy and gradient-based, as nn.Modules."""
from .data import PreparedImage, prepare_image
from .losses import least_squares, poisson_nll
from .richardson_lucy import RichardsonLucy, RLHistory, RLResult, ZeroSensitivityWarning

__all__ = [
    "PreparedImage",
    "RLHistory",
    "RLResult",
    "RichardsonLucy",
    "ZeroSensitivityWarning",
    "least_squares",
    "poisson_nll",
    "prepare_image",
]
