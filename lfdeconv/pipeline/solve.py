"""The reconstruction of one image (or a batch) by the configured method: Richardson–Lucy or the gradient method.

Each adapter returns the volume tensor and a summary dict (``iterations``, ``stop_reason``,
``last_rel_change`` and the method's own records) that the metrics and the series store keep.
"""
from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any, Callable

from lfdeconv.config import ConfigError, ReconstructionConfig, StopConfig

if TYPE_CHECKING:
    import torch

    from lfdeconv.projector.module import LightFieldProjector

__all__ = ["reconstruct", "run_rl", "run_gradient", "gradient_stop", "SUMMARY_KEYS"]

#: The summary entries a series keeps per frame in its store.
SUMMARY_KEYS = ("iterations", "stop_reason", "final_nll", "final_loss", "last_rel_change")


def reconstruct(projector: "LightFieldProjector", image: "torch.Tensor", rc: ReconstructionConfig,
                clamp_negative: bool, progress: bool) -> tuple["torch.Tensor", dict[str, Any]]:
    """Run the configured method on one image; returns (volume tensor, summary dict).

    The default ``reconstruct`` stage of :class:`~lfdeconv.pipeline.context.Stages`.
    """
    run = run_gradient if rc.method == "gradient" else run_rl
    return run(projector, image, rc, clamp_negative, progress)


def run_rl(projector: "LightFieldProjector", image: "torch.Tensor", rc: ReconstructionConfig, clamp_negative: bool,
           progress: bool) -> tuple["torch.Tensor", dict[str, Any]]:
    """Richardson–Lucy (plain or accelerated) on one image; returns (volume tensor, summary dict)."""
    from lfdeconv.reconstruct import RichardsonLucy

    try:
        rl = RichardsonLucy(projector, max_iter=rc.iterations, rel_tol=rc.stop.rel_change,
                            time_limit_s=rc.stop.time_limit_s, accelerate=rc.method == "rl_accelerated",
                            progress=progress, clamp_negative=clamp_negative, **rc.options)
    except TypeError as exc:
        raise ConfigError(f"reconstruction.options: {exc}") from exc
    volume, hist = rl.reconstruct(image)
    summary = {"iterations": hist.iterations, "stop_reason": hist.stop_reason,
               "final_nll": hist.final_nll,
               "last_rel_change": hist.rel_change[-1] if hist.rel_change else None,
               "zero_sensitivity_voxels": hist.zero_sensitivity_voxels, "clamped_pixels": hist.clamped_pixels,
               "nll": hist.nll, "rel_change": hist.rel_change}
    return volume, summary


def gradient_stop(stop: StopConfig, start: "torch.Tensor") -> tuple[Callable[[int, float, Any], bool], dict[str, Any]]:
    """A ``fit`` callback applying ``reconstruction.stop`` to the gradient method, and its state.

    The relative change is Richardson–Lucy's (:func:`~lfdeconv.reconstruct.richardson_lucy.relative_change`),
    so ``reconstruction.stop.rel_change`` means the same for every method.
    """
    import torch

    from lfdeconv.reconstruct.richardson_lucy import relative_change

    state = {"prev": start.detach().clone(), "t0": time.perf_counter(), "rel": None, "why": "iterations"}

    def callback(step: int, loss: float, m: Any) -> bool:
        with torch.no_grad():
            v = m.volume().detach()
            rel = float(relative_change(v[None], state["prev"][None])[0])
            state["prev"] = v.clone()
        state["rel"] = rel
        if stop.rel_change is not None and rel < stop.rel_change:
            state["why"] = f"relative change {rel:.3g} < {stop.rel_change:g}"
            return True
        if stop.time_limit_s is not None and time.perf_counter() - state["t0"] > stop.time_limit_s:
            state["why"] = f"time limit {stop.time_limit_s:g} s"
            return True
        return False

    return callback, state


def run_gradient(projector: "LightFieldProjector", image: "torch.Tensor", rc: ReconstructionConfig,
                 clamp_negative: bool, progress: bool) -> tuple["torch.Tensor", dict[str, Any]]:
    """The gradient method on one image; returns (volume tensor, summary dict)."""
    from lfdeconv.reconstruct.gradient import GradientReconstruction

    try:
        model = GradientReconstruction(projector, image, loss=rc.loss, regularizer=rc.regularizer,
                                       clamp_negative=clamp_negative, **rc.options)
    except TypeError as exc:
        raise ConfigError(f"reconstruction.options: {exc}") from exc
    callback, state = gradient_stop(rc.stop, model.volume())
    hist = model.fit(rc.iterations, rc.optimizer, lr=rc.step_size, callback=callback, progress=progress)
    summary = {"iterations": hist.iterations, "stop_reason": state["why"], "final_loss": hist.final_loss,
               "last_rel_change": state["rel"], "loss": hist.loss, "notes": hist.notes}
    return model.volume().detach(), summary
