"""The synthetic data of a run (``data.synthetic``): a phantom imaged through the run's projector with Poisson noise."""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from lfdeconv.config import ConfigError
from lfdeconv.pipeline.context import RunContext

if TYPE_CHECKING:
    from lfdeconv.pipeline.psf_source import LoadedPSF
    from lfdeconv.projector.module import LightFieldProjector

__all__ = ["synthetic_data"]


def synthetic_data(ctx: RunContext, psf: "LoadedPSF", projector: "LightFieldProjector",
                   background: Any) -> tuple[np.ndarray, np.ndarray]:
    """Image a phantom through the projector with Poisson noise: (the image, the ground truth)."""
    import torch

    from lfdeconv.simulate.phantom import make_phantom

    cfg = ctx.cfg
    synthetic, dtype, device = cfg.data.synthetic, projector.dtype, projector.device
    Y, X = synthetic.size
    rng = np.random.default_rng(cfg.seed)
    adaptive = hasattr(projector, "from_stack")  # a depth-adaptive grid: the phantom on its finest grid
    shape = (projector.n_z, *projector.finest_grid.volume_shape((Y, X))) if adaptive else projector.volume_shape((Y, X))
    with ctx.timer("phantom"):
        g = make_phantom(synthetic.phantom, shape, synthetic.count, rng,
                         z_scale_px=psf.dz / max(psf.voxel[1], 1e-12) if psf.voxel != (1.0, 1.0) else 4.0)
    with ctx.timer("project + Poisson noise"):
        with torch.no_grad():
            volume = torch.from_numpy(g).to(dtype=dtype, device=device)
            if adaptive:  # each coarse voxel holds the light of the finest voxels in its cell
                volume = projector.from_stack(volume, (Y, X))
            clean = projector.forward_project(volume, image_shape=(Y, X), apply_gain=False)
        scale = synthetic.photons / float(clean.max())
        truth = g * scale
        bg_t = background if background is not None else 0.0
        if isinstance(bg_t, torch.Tensor) and tuple(bg_t.shape) != (Y, X):
            raise ConfigError(f"scene.background: the background image is {tuple(bg_t.shape)}, the synthetic "
                              f"images are {(Y, X)}")
        mu = (clean * scale + (bg_t.to(device) if isinstance(bg_t, torch.Tensor) else bg_t)).double().clamp_min(0)
        if synthetic.noise == "poisson":
            gen = torch.Generator(device="cpu").manual_seed(cfg.seed)
            image = torch.poisson(mu.cpu(), generator=gen)
        else:
            image = mu.cpu()
    return image.numpy().astype(np.float32), truth
