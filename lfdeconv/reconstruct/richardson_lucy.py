"""Richardson–Lucy (MLEM) reconstruction of a light-field volume, guarded for extreme data.

The update is the paper's eq. (2) with the background inside the model::

    g ← g · Hᵀ( f / (H g + b) ) / Hᵀ1

* ``Hᵀ1`` (the sensitivity) is computed once per image shape. Voxels no pixel sees have zero
  sensitivity: they are set to 0, never divided by, counted and reported with a warning.
* The background ``b`` lives in the projector; it is never subtracted from the data.
* The guard on ``H g + b`` scales with the data and the dtype: denominators are clamped at
  ``eps(dtype) · max(f)``, so photon counts, 1e-30 and 1e30 images behave alike. The data are
  also scaled internally by a power of two (exact in floating point) so that ``f`` is of order 1.
* The estimate stays ≥ 0. Subnormal PSF values are flushed to zero by the projector (they slow
  CPU arithmetic 15–20×; see ``scripts/bench_denormals.py``), and the data scaling keeps the
  iterates in the normal range.
* Biggs–Andrews acceleration (``accelerate=True``): vector extrapolation with ``α ∈ [0, 1]``
  computed from float64 dot products.
"""
from __future__ import annotations

import math
import time
import warnings
import weakref
from dataclasses import dataclass, field
from typing import Callable, NamedTuple, Optional

import numpy as np
import torch
from torch import nn

from ..projector import LightFieldProjector
from .data import prepare_image
from .losses import poisson_nll

Callback = Callable[[int, torch.Tensor, dict], Optional[bool]]


class ZeroSensitivityWarning(UserWarning):
    """Some voxels are seen by no pixel (``Hᵀ1 = 0``); they are reconstructed as 0."""


@dataclass
class RLHistory:
    """What a Richardson–Lucy run did.

    ``nll[k]`` is the Poisson negative log-likelihood (without ``log f!``; summed over the batch)
    of the estimate that iteration ``k`` projected: ``g_k`` for plain RL, the extrapolated point
    with acceleration. ``rel_change[k] = ‖g_{k+1} − g_k‖ / ‖g_k‖`` (largest over the batch).
    ``final_nll`` is that of the returned volume.
    """

    nll: list[float] = field(default_factory=list)
    rel_change: list[float] = field(default_factory=list)
    alpha: list[float] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)
    final_nll: float = math.nan
    iterations: int = 0
    stop_reason: str = ""
    zero_sensitivity_voxels: int = 0
    input_dtype: str = ""
    compute_dtype: str = ""
    clamped_pixels: int = 0

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class RLResult(NamedTuple):
    volume: torch.Tensor  # ([B,] n_z, Y, X), same units as the data / PSF
    history: RLHistory


def _power_of_two_scale(x: torch.Tensor) -> float:
    """A power of two near ``max(x)`` (1 for an all-zero ``x``): dividing by it is exact."""
    peak = float(x.max()) if x.numel() else 0.0
    return 1.0 if peak <= 0.0 else 2.0 ** math.floor(math.log2(peak))


class RichardsonLucy(nn.Module):
    """Richardson–Lucy deconvolution with a :class:`~lfdeconv.LightFieldProjector`.

    Parameters
    ----------
    projector : LightFieldProjector
        The model ``H g + b`` (its background is used as ``b``). Its dtype is the compute dtype.
    max_iter : int
        Iteration limit.
    rel_tol : float, optional
        Stop when the relative change of the estimate falls below this.
    time_limit_s : float, optional
        Stop after this many seconds.
    accelerate : bool
        Biggs–Andrews acceleration.
    progress : bool
        Show a tqdm progress bar (off by default in the library; the CLI turns it on).
    clamp_negative : bool
        Set negative data to 0 instead of raising (reported in the history).

    Shapes
    ------
    image ``(Y, X)`` → volume ``(n_z, Y, X)``; batch ``(B, Y, X)`` → ``(B, n_z, Y, X)``.
    """

    def __init__(
        self,
        projector: LightFieldProjector,
        *,
        max_iter: int = 50,
        rel_tol: float | None = None,
        time_limit_s: float | None = None,
        accelerate: bool = False,
        progress: bool = False,
        clamp_negative: bool = False,
    ) -> None:
        super().__init__()
        if not isinstance(projector, LightFieldProjector):
            raise TypeError(f"projector must be a LightFieldProjector, got {type(projector).__name__}")
        if projector.dtype not in (torch.float32, torch.float64):
            raise TypeError(f"the projector is {projector.dtype}; RL computes in float32 or float64: call projector.to(torch.float32)")
        if projector.psf_requires_grad:
            warnings.warn(
                "the projector's PSF requires grad, so its transpose and weights are rebuilt on every "
                "projection; for Richardson–Lucy build it from a detached PSF: LightFieldProjector(H.detach())",
                UserWarning,
                stacklevel=2,
            )
        if max_iter < 0:
            raise ValueError(f"max_iter must be ≥ 0, got {max_iter}")
        if rel_tol is not None and rel_tol < 0:
            raise ValueError(f"rel_tol must be ≥ 0, got {rel_tol}")
        self.projector = projector
        self.max_iter = int(max_iter)
        self.rel_tol = rel_tol
        self.time_limit_s = time_limit_s
        self.accelerate = accelerate
        self.progress = progress
        self.clamp_negative = clamp_negative
        self._sensitivity: dict[tuple[int, int], tuple[tuple, torch.Tensor]] = {}  # shape -> (sources, Hᵀ1)
        self.history: RLHistory | None = None

    def sensitivity(self, image_shape: tuple[int, int]) -> torch.Tensor:
        """``Hᵀ1`` for this image shape, ``(n_z, Y, X)``; computed once and cached.

        The cache is recomputed when the projector's weights change (``.to()``, a loaded state
        dict, an in-place edit of the weights).
        """
        key = tuple(int(s) for s in image_shape)
        P = self.projector
        # what the back projection reads: by identity (weak references, so no stale id can match
        # and nothing is kept alive) and by in-place version
        sources = [t for t in (P.H, getattr(P, "weight_back", None), getattr(P, "gain", None)) if t is not None]
        entry = self._sensitivity.get(key)
        current = entry is not None and len(entry[0]) == len(sources) and all(
            ref() is t and version == t._version for (ref, version), t in zip(entry[0], sources)
        )
        if not current:
            with torch.no_grad():
                sens = P.sensitivity(key)
            entry = (tuple((weakref.ref(t), t._version) for t in sources), sens)
            self._sensitivity[key] = entry
        return entry[1]

    def forward(self, image: torch.Tensor | np.ndarray, init: torch.Tensor | None = None, callback: Callback | None = None) -> torch.Tensor:
        """Reconstruct and return the volume; the history is kept in ``self.history``."""
        return self.reconstruct(image, init=init, callback=callback).volume

    @torch.no_grad()
    def reconstruct(self, image: torch.Tensor | np.ndarray, init: torch.Tensor | None = None, callback: Callback | None = None) -> RLResult:
        """Run RL on ``image``; see the class docstring. ``callback(k, volume, stats)`` may return True to stop."""
        P = self.projector
        prepared = prepare_image(image, dtype=P.dtype, device=P.device, clamp_negative=self.clamp_negative)
        f = prepared.image
        batched = f.ndim == 3
        if not batched:
            f = f[None]
        B, Y, X = f.shape
        P.check_image_shape((Y, X))
        hist = RLHistory(input_dtype=prepared.input_dtype, compute_dtype=str(P.dtype).replace("torch.", ""), clamped_pixels=prepared.clamped_pixels)

        sens = self.sensitivity((Y, X))
        seen = sens > 16 * torch.finfo(sens.dtype).tiny  # 1 / sens stays finite
        hist.zero_sensitivity_voxels = int((~seen).sum())
        if hist.zero_sensitivity_voxels:
            warnings.warn(
                f"{hist.zero_sensitivity_voxels} voxel(s) are seen by no pixel (zero sensitivity Hᵀ1); "
                "they are reconstructed as 0. Model only the depths and region the data constrain.",
                ZeroSensitivityWarning,
                stacklevel=3,
            )
        inv_sens = torch.where(seen, 1.0 / torch.where(seen, sens, torch.ones_like(sens)), torch.zeros_like(sens))

        # Exact power-of-two scaling of data and background to order 1.
        scale = torch.tensor([_power_of_two_scale(f[b]) for b in range(B)], dtype=P.dtype, device=P.device).view(B, 1, 1)
        f_n = f / scale
        f_n.masked_fill_(f_n < torch.finfo(P.dtype).tiny, 0)  # below 1e-38 of the peak: no subnormal data
        background = P.background
        b_n = None if background is None else background / scale
        eps = torch.finfo(P.dtype).eps
        tiny = torch.finfo(P.dtype).tiny
        guard = (eps * f_n.amax(dim=(-2, -1), keepdim=True)).clamp(min=torch.finfo(P.dtype).tiny)

        g = self._initial_volume(init, f_n, b_n, sens, seen, B, batched, scale)

        def expected(vol: torch.Tensor) -> torch.Tensor:
            mu = P.A(vol)
            return mu if b_n is None else mu + b_n

        def nll_of(mu: torch.Tensor) -> float:
            return float(poisson_nll(mu.to(torch.float64) * scale.double(), f.to(torch.float64)))

        progress_bar = None
        if self.progress:
            from tqdm.auto import tqdm

            progress_bar = tqdm(total=self.max_iter, desc="Richardson–Lucy", unit="it")
        t_start = time.perf_counter()
        g_prev = None
        step_prev = step_prev2 = None
        hist.stop_reason = "max_iter"
        try:
            for k in range(self.max_iter):
                alpha = torch.zeros((B, 1, 1, 1), dtype=torch.float64, device=P.device)
                if self.accelerate and step_prev is not None and step_prev2 is not None:
                    num = (step_prev.double() * step_prev2.double()).sum(dim=(1, 2, 3), keepdim=True)
                    den = (step_prev2.double() ** 2).sum(dim=(1, 2, 3), keepdim=True)
                    alpha = torch.where(den > 0, num / den.clamp(min=1e-300), torch.zeros_like(den)).clamp(0.0, 1.0)
                if self.accelerate and g_prev is not None:
                    y = (g + alpha.to(P.dtype) * (g - g_prev)).clamp_(min=0)
                else:
                    y = g
                mu = expected(y)
                hist.nll.append(nll_of(mu))
                ratio = f_n / torch.maximum(mu, guard)
                g_new = y * P.A_adjoint(ratio) * inv_sens
                # ≥ 0, and no subnormals: dark voxels decay geometrically under RL and would reach
                # the subnormal range in long runs, where CPU arithmetic is ~20× slower.
                g_new.masked_fill_(g_new < tiny, 0)
                if self.accelerate:
                    step_prev2, step_prev = step_prev, g_new - y
                diff = torch.linalg.vector_norm((g_new - g).double().flatten(1), dim=1)
                norm = torch.linalg.vector_norm(g.double().flatten(1), dim=1)
                rel = torch.where(norm > 0, diff / norm.clamp(min=1e-300), (diff > 0).double() * math.inf)
                rel_change = float(rel.max()) if rel.numel() else 0.0
                g_prev, g = g, g_new
                hist.rel_change.append(rel_change)
                hist.alpha.append(float(alpha.max()))
                elapsed = time.perf_counter() - t_start
                hist.seconds.append(elapsed)
                hist.iterations = k + 1
                if progress_bar is not None:
                    progress_bar.update(1)
                    progress_bar.set_postfix(nll=f"{hist.nll[-1]:.6g}", change=f"{rel_change:.2e}")
                if callback is not None:
                    stats = {"nll": hist.nll[-1], "rel_change": rel_change, "alpha": hist.alpha[-1], "seconds": elapsed}
                    volume_view = g * scale.view(B, 1, 1, 1)
                    if callback(k, volume_view if batched else volume_view[0], stats):
                        hist.stop_reason = "callback"
                        break
                if not bool(torch.isfinite(g).all()):
                    raise FloatingPointError(f"non-finite values appeared at iteration {k}; this is a bug, please report it")
                if self.rel_tol is not None and rel_change < self.rel_tol:
                    hist.stop_reason = "rel_tol"
                    break
                if self.time_limit_s is not None and elapsed >= self.time_limit_s:
                    hist.stop_reason = "time_limit"
                    break
            hist.final_nll = nll_of(expected(g))
        finally:
            if progress_bar is not None:
                progress_bar.close()
        volume = g * scale.view(B, 1, 1, 1)
        self.history = hist
        return RLResult(volume if batched else volume[0], hist)

    def _initial_volume(self, init, f_n, b_n, sens, seen, B, batched, scale) -> torch.Tensor:
        P = self.projector
        n_z, (Y, X) = P.n_z, f_n.shape[-2:]
        if init is not None:
            init = torch.as_tensor(init, dtype=P.dtype, device=P.device)
            expected_shape = (B, n_z, Y, X) if batched else (n_z, Y, X)
            if tuple(init.shape) != expected_shape:
                raise ValueError(f"init has shape {tuple(init.shape)}; expected {expected_shape}")
            if not bool(torch.isfinite(init).all()) or bool((init < 0).any()):
                raise ValueError("init must be finite and nonnegative")
            g = (init if batched else init[None]) / scale.view(B, 1, 1, 1)
            return torch.where(seen, g, torch.zeros_like(g)).clone()
        # Mean flux: the constant c with Σ(H c + b) = Σ f.
        total_h = float(sens.sum(dtype=torch.float64))
        g = torch.zeros((B, n_z, Y, X), dtype=P.dtype, device=P.device)
        for b in range(B):
            total_f = float(f_n[b].sum(dtype=torch.float64))
            total_b = 0.0 if b_n is None else float(torch.broadcast_to(b_n[b], (Y, X)).sum(dtype=torch.float64))
            c = (total_f - total_b) / total_h if total_h > 0 else 0.0
            if c <= 0.0 and total_f > 0.0:
                c = 1e-3 * total_f / total_h  # background explains the data: start low, not at zero
            g[b] = torch.where(seen, torch.full_like(sens, max(c, 0.0)), torch.zeros_like(sens))
        return g
