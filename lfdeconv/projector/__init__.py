"""The forward projector ``f = H g + b`` and its exact adjoint: polyphase taps, weights, GEMM kernels, the module, scenes."""
from lfdeconv.projector import functional
from lfdeconv.projector.adaptive import AdaptiveGridProjector, adaptive_projector, group_depths
from lfdeconv.projector.module import AdjointView, LightFieldProjector
from lfdeconv.projector.scene import (
    KernelSupport,
    Scene,
    ScenedProjector,
    crop_kernels,
    kernel_support,
    restrict_psf,
    shift_lattice,
)

__all__ = ["functional", "AdaptiveGridProjector", "AdjointView", "KernelSupport", "LightFieldProjector", "Scene",
           "ScenedProjector", "adaptive_projector", "crop_kernels", "group_depths", "kernel_support", "restrict_psf",
           "shift_lattice"]
