"""Training data on the fly: random scenes imaged by the exact projector, with Poisson noise and a camera offset.

Scene ``i`` of a :class:`SceneDataset` is a pure function of ``(seed, i)``: the same with any number
of DataLoader workers, and a dataset started at ``start = n`` continues a stream after its ``n``-th
scene (what a resumed training needs). Training scenes are imaged by the projector the network is
trained for; evaluation scenes (:class:`FinerRenderer`) are drawn on a grid finer in depth and
imaged by a PSF simulated there, then binned back, so that the evaluation does not commit the
inverse crime of imaging and reconstructing with the same operator.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterator, NamedTuple, Sequence

import numpy as np
import torch

from lfdeconv.projector.module import LightFieldProjector
from lfdeconv.reconstruct.learned.primitives import SCENE_KINDS, draw_objects

__all__ = ["FinerRenderer", "Sample", "SceneConfig", "SceneDataset", "evaluation_dataset", "finer_depths",
           "finer_renderer_for_optics"]


@dataclass(frozen=True)
class SceneConfig:
    """The distribution of random scenes. Ranges are ``(low, high)``, inclusive.

    kinds : the object kinds to draw from (:data:`~lfdeconv.reconstruct.learned.primitives.SCENE_KINDS`);
        each scene mixes one or two of them.
    kind_weights : relative chance of each kind (``None``: equal).
    count : objects per scene (uniform integer).
    photons : peak of the clean image ``A g`` in photons (log-uniform), as ``data.synthetic.photons``.
    background : camera offset / background ``b`` in photons per pixel (uniform), part of the model.
    z_scale_px : lateral voxels per depth plane (shells are spheres in the sample).
    """

    kinds: tuple[str, ...] = SCENE_KINDS
    kind_weights: tuple[float, ...] | None = None
    count: tuple[int, int] = (4, 20)
    photons: tuple[float, float] = (100.0, 1000.0)
    background: tuple[float, float] = (1.0, 4.0)
    z_scale_px: float = 4.0

    def __post_init__(self) -> None:
        if not self.kinds or any(k not in SCENE_KINDS for k in self.kinds):
            raise ValueError(f"kinds must be a non-empty subset of {list(SCENE_KINDS)}, got {list(self.kinds)}")
        if self.kind_weights is not None and (len(self.kind_weights) != len(self.kinds) or min(self.kind_weights) < 0
                                              or sum(self.kind_weights) <= 0):
            raise ValueError("kind_weights must give one nonnegative weight per kind, not all zero")
        if not 0 <= self.count[0] <= self.count[1]:
            raise ValueError(f"count must be (low, high) with 0 ≤ low ≤ high, got {self.count}")
        if not 0 < self.photons[0] <= self.photons[1]:
            raise ValueError(f"photons must be (low, high) with 0 < low ≤ high, got {self.photons}")
        if not 0 <= self.background[0] <= self.background[1]:
            raise ValueError(f"background must be (low, high) with 0 ≤ low ≤ high, got {self.background}")


class Sample(NamedTuple):
    """One scene: ``image`` ``(Y, X)`` counts, ``volume`` ``(n_z, V_y, V_x)`` truth in photons, ``background`` ``()``."""

    image: torch.Tensor
    volume: torch.Tensor
    background: torch.Tensor


class FinerRenderer:
    """Images scenes drawn on a depth grid ``depth_factor`` times finer than the training grid.

    ``fine_projector`` has ``n_z · depth_factor`` depths, ``depth_factor`` consecutive ones per
    training depth (:func:`finer_depths`), on the same lateral grid. The truth returned is the fine
    volume summed over each group of sub-depths (photons are conserved).
    """

    def __init__(self, fine_projector: LightFieldProjector, depth_factor: int) -> None:
        if depth_factor < 1 or fine_projector.n_z % depth_factor:
            raise ValueError(f"the fine projector's {fine_projector.n_z} depths are not {depth_factor} per training depth")
        self.projector = fine_projector
        self.depth_factor = int(depth_factor)

    def render(self, fine: np.ndarray, image_shape: tuple[int, int]) -> tuple[torch.Tensor, np.ndarray]:
        """The clean image ``(Y, X)`` (float64) of a fine volume and its truth on the training grid."""
        P = self.projector
        with torch.no_grad():
            clean = P.forward_project(torch.from_numpy(fine).to(P.dtype), image_shape=image_shape).double()
        n_z = fine.shape[0] // self.depth_factor
        return clean, fine.reshape(n_z, self.depth_factor, *fine.shape[1:]).sum(1)


def finer_depths(depths_um: Sequence[float], depth_factor: int) -> list[float]:
    """``depth_factor`` depths evenly inside each depth's slab (half way to its neighbours), in order (µm)."""
    d = [float(v) for v in depths_um]
    if depth_factor < 1:
        raise ValueError(f"depth_factor must be ≥ 1, got {depth_factor}")
    if len(d) == 1:  # no neighbours: a slab of 1 µm
        return [d[0] - 0.5 + (j + 0.5) / depth_factor for j in range(depth_factor)]
    out = []
    for k, z in enumerate(d):
        lo = z - (z - d[k - 1]) / 2 if k > 0 else z - (d[1] - d[0]) / 2
        hi = z + (d[k + 1] - z) / 2 if k + 1 < len(d) else z + (d[-1] - d[-2]) / 2
        out += [lo + (hi - lo) * (j + 0.5) / depth_factor for j in range(depth_factor)]
    return out


def finer_renderer_for_optics(optics, depths_um: Sequence[float], depth_factor: int = 3, *,
                              dtype: torch.dtype = torch.float32, **simulate_options) -> FinerRenderer:
    """A :class:`FinerRenderer` whose PSF is simulated (:mod:`lfdeconv.simulate`) at :func:`finer_depths`."""
    from lfdeconv.simulate.cache import cached_simulate_psf

    result = cached_simulate_psf(optics, finer_depths(depths_um, depth_factor), **simulate_options)
    return FinerRenderer(LightFieldProjector(result.psf.H.detach().to(dtype)), depth_factor)


class SceneDataset(torch.utils.data.IterableDataset):
    """Random scenes imaged by ``projector``: yields :class:`Sample` ``(image, volume, background)``.

    Parameters
    ----------
    projector : the model the network is trained for; its grid gives the volume's shape
        ``projector.volume_shape(image_shape)``. Its own background is not used: each scene draws its
        ``b`` from ``scenes.background``.
    image_shape : ``(Y, X)`` in pixels.
    seed : scene ``i`` is drawn from ``numpy.random.default_rng([seed, i])``.
    scenes : the scene distribution.
    length : number of scenes (``None``: endless).
    start : index of the first scene (a resumed stream).
    renderer : ``None`` images with ``projector`` (training); a :class:`FinerRenderer` draws and images
        on a finer depth grid (evaluation without the inverse crime).
    """

    def __init__(self, projector: LightFieldProjector, image_shape: tuple[int, int], *, seed: int = 0,
                 scenes: SceneConfig = SceneConfig(), length: int | None = None, start: int = 0,
                 renderer: FinerRenderer | None = None) -> None:
        super().__init__()
        if renderer is not None and (renderer.projector.n_z != projector.n_z * renderer.depth_factor
                                     or renderer.projector.grid.voxels != projector.grid.voxels):
            raise ValueError("the renderer's projector must have depth_factor depths per depth of the projector, "
                             "on the same voxel grid")
        self.projector = projector
        self.image_shape = (int(image_shape[0]), int(image_shape[1]))
        self.volume_shape = projector.volume_shape(self.image_shape)
        self.seed, self.scenes, self.length, self.start, self.renderer = int(seed), scenes, length, int(start), renderer

    def from_position(self, start: int) -> "SceneDataset":
        """The same stream, beginning at scene ``start``."""
        return SceneDataset(self.projector, self.image_shape, seed=self.seed, scenes=self.scenes, length=self.length,
                            start=start, renderer=self.renderer)

    def __len__(self) -> int:
        if self.length is None:
            raise TypeError("an endless SceneDataset has no length")
        return max(self.length - self.start, 0)

    def __iter__(self) -> Iterator[Sample]:
        info = torch.utils.data.get_worker_info()
        worker, workers = (0, 1) if info is None else (info.id, info.num_workers)
        i = self.start + worker
        while self.length is None or i < self.length:
            yield self.sample(i)
            i += workers

    def draw_volume(self, rng: np.random.Generator, planes_per_unit: int = 1) -> np.ndarray:
        """A random unitless scene ``(n_z · planes_per_unit, V_y, V_x)`` with peak 1 (float64)."""
        cfg = self.scenes
        n_z, V_y, V_x = self.volume_shape
        vol = np.zeros((n_z * planes_per_unit, V_y, V_x))
        weights = None if cfg.kind_weights is None else np.asarray(cfg.kind_weights, float) / sum(cfg.kind_weights)
        n_kinds = 1 if len(cfg.kinds) == 1 or rng.random() < 0.5 else 2
        kinds = rng.choice(len(cfg.kinds), size=n_kinds, replace=False, p=weights)
        total = int(rng.integers(cfg.count[0], cfg.count[1] + 1))
        for j, k in enumerate(kinds):
            count = total // n_kinds + (1 if j < total % n_kinds else 0)
            part = np.zeros_like(vol)
            draw_objects(cfg.kinds[int(k)], part, count, rng, planes_per_unit=planes_per_unit, z_scale_px=cfg.z_scale_px)
            vol += (part / part.max() if part.max() > 0 else part) * rng.uniform(0.5, 1.0)
        return vol / vol.max() if vol.max() > 0 else vol

    def sample(self, i: int) -> Sample:
        """Scene ``i``: drawn, imaged, scaled to its photon level, offset and Poisson-sampled."""
        rng = np.random.default_rng([self.seed, int(i)])
        cfg, P = self.scenes, self.projector
        factor = 1 if self.renderer is None else self.renderer.depth_factor
        vol = self.draw_volume(rng, factor)
        if self.renderer is None:
            with torch.no_grad():
                clean = P.forward_project(torch.from_numpy(vol).to(P.dtype), image_shape=self.image_shape).double()
            truth = vol
        else:
            clean, truth = self.renderer.render(vol, self.image_shape)
        photons = math.exp(rng.uniform(math.log(cfg.photons[0]), math.log(cfg.photons[1])))
        background = rng.uniform(*cfg.background)
        peak = float(clean.max())
        scale = photons / peak if peak > 0 else 0.0
        expected = (clean.numpy() * scale + background).clip(min=0)
        image = rng.poisson(expected).astype(np.float64)
        return Sample(torch.from_numpy(image).to(P.dtype), torch.from_numpy(truth * scale).to(P.dtype),
                      torch.tensor(background, dtype=P.dtype))


def evaluation_dataset(projector: LightFieldProjector, image_shape: tuple[int, int], *, optics=None,
                       depths_um: Sequence[float] | None = None, seed: int = 10_000, length: int = 8,
                       scenes: SceneConfig = SceneConfig(), depth_factor: int = 3,
                       dtype: torch.dtype | None = None) -> SceneDataset:
    """Held-out scenes for evaluation: a seed apart from training's, rendered on a finer depth grid.

    With ``optics`` and ``depths_um`` (the training PSF's) the fine PSF is simulated at
    :func:`finer_depths`; without them (a PSF read from a file) the scenes are imaged by the
    training projector itself, which is the inverse crime (say so when reporting).
    """
    renderer = None
    if optics is not None and depths_um is not None:
        renderer = finer_renderer_for_optics(optics, depths_um, depth_factor, dtype=dtype or projector.dtype)
    return SceneDataset(projector, image_shape, seed=seed, scenes=scenes, length=length, renderer=renderer)
