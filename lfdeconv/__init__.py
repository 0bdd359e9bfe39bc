"""lfdeconv: exact, fast 3D light-field deconvolution in PyTorch.

The public API is this one import::

    import lfdeconv
    Ht = lfdeconv.transpose_psf(H)                 # exact transposed PSF, by index mapping
    P = lfdeconv.LightFieldProjector(H)            # f = H g + b and its exact adjoint

The names are imported on first use (a module ``__getattr__``), so that ``import lfdeconv`` and
``lfdeconv --version`` do not load torch; ``from lfdeconv import transpose_psf`` works as usual.
"""
from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__version__ = "0.1.0"

#: public name -> the module that defines it (a subpackage's own name maps to itself)
_HOMES: dict[str, str] = {
    **dict.fromkeys(["back_project", "forward_project"], "lfdeconv.projector.projection"),
    "polyphase_weight": "lfdeconv.projector.weights",
    **dict.fromkeys(["CompatibilityWarning", "TransposeIndex", "prevedel_dropped_mass", "transpose_index",
                     "transpose_psf", "transpose_psf_by_depth"], "lfdeconv.transpose.mapping"),
    "LightFieldProjector": "lfdeconv.projector.module",
    **dict.fromkeys(["GradientReconstruction", "NonFiniteError", "RegularizerConfig", "RichardsonLucy",
                     "reconstruct_gradient"], "lfdeconv.reconstruct"),
    "Scene": "lfdeconv.projector.scene",
    **{name: f"lfdeconv.{name}" for name in ("config", "core", "io", "pipeline", "projector", "raw", "reconstruct",
                                             "simulate", "transpose", "viz", "interop", "cli")},
    **dict.fromkeys(["FitResult", "fit_psf"], "lfdeconv.simulate.fit"),
    **dict.fromkeys(["PRESETS", "OpticsParams", "SimulatedPSF", "load_optics", "simulate_psf"], "lfdeconv.simulate"),
    **dict.fromkeys(["PSF_AXES", "PSFShape", "pad_kernel_to_odd", "validate_psf"], "lfdeconv.core.psf"),
}

#: reached as attributes (``lfdeconv.projector...``) but left out of ``from lfdeconv import *``
_PACKAGES_NOT_STARRED = {"core", "pipeline", "projector", "reconstruct", "transpose", "viz", "interop", "cli"}

__all__ = ["__version__", *(name for name in _HOMES if name not in _PACKAGES_NOT_STARRED)]

if TYPE_CHECKING:  # for type checkers and IDEs: the names as eager imports
    from lfdeconv import config, io, raw, simulate  # noqa: F401
    from lfdeconv.core.psf import PSF_AXES, PSFShape, pad_kernel_to_odd, validate_psf  # noqa: F401
    from lfdeconv.projector.module import LightFieldProjector  # noqa: F401
    from lfdeconv.projector.projection import back_project, forward_project  # noqa: F401
    from lfdeconv.projector.scene import Scene  # noqa: F401
    from lfdeconv.projector.weights import polyphase_weight  # noqa: F401
    from lfdeconv.reconstruct import (GradientReconstruction, NonFiniteError, RegularizerConfig,  # noqa: F401
                                      RichardsonLucy, reconstruct_gradient)
    from lfdeconv.simulate import PRESETS, OpticsParams, SimulatedPSF, load_optics, simulate_psf  # noqa: F401
    from lfdeconv.simulate.fit import FitResult, fit_psf  # noqa: F401
    from lfdeconv.transpose.mapping import (CompatibilityWarning, TransposeIndex,  # noqa: F401
                                            prevedel_dropped_mass, transpose_index, transpose_psf,
                                            transpose_psf_by_depth)


def __getattr__(name: str) -> object:
    """A public name, imported from its module on first use (then kept here); ``lenslets``, the former
    module of the lattice and the rectification, is now :mod:`lfdeconv.raw`."""
    home = _HOMES.get(name)
    if home is not None:
        module = importlib.import_module(home)
        value = module if home == f"lfdeconv.{name}" else getattr(module, name)
        globals()[name] = value
        return value
    if name == "lenslets":
        import warnings

        warnings.warn("lfdeconv.lenslets is now lfdeconv.raw", DeprecationWarning, stacklevel=2)
        return importlib.import_module("lfdeconv.raw")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    """The module's names, the lazily imported public names included."""
    return sorted(set(globals()) | set(__all__))
