"""Self-supervised fine-tuning on a measured frame, in the spirit of SeReNet: the physics is the teacher.

There is no truth for a real sample, but there is the forward model: a network's volume ``x = net(f)``
predicts the image ``A x + b``, and the Poisson likelihood of the frame ``f`` under that prediction
says how well it explains the data. :func:`finetune` lowers that negative log-likelihood (plus a
small total-variation prior, which keeps the network from fitting the noise with lenslet-periodic
artifacts) for a few steps, starting from a network trained on synthetic scenes.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import torch
from torch import nn

from lfdeconv.core.errors import UserError
from lfdeconv.reconstruct.learned.training import poisson_loss
from lfdeconv.reconstruct.regularizers import total_variation

__all__ = ["FinetuneResult", "finetune", "poisson_deviance"]


class FinetuneResult(NamedTuple):
    """The fine-tuned model and one record per step: ``step``, ``loss``, ``nll`` (per pixel), ``tv``."""

    model: nn.Module
    history: list[dict[str, float]]


def _background_tensor(background: Any, like: torch.Tensor) -> torch.Tensor:
    if background is None:
        return torch.zeros((), dtype=like.dtype, device=like.device)
    return torch.as_tensor(background, dtype=like.dtype, device=like.device)


def poisson_deviance(projector, volume: torch.Tensor, image: torch.Tensor, background: Any = None) -> float:
    """Poisson NLL per pixel of ``A volume + b`` against ``image``, less its value at a perfect fit (0 is perfect).

    ``volume`` ``(n_z, V_y, V_x)`` in photons, ``image`` ``(Y, X)`` counts; ``background`` ``None``
    means the projector's (or none). Comparable between methods on one frame: lower explains the data better.
    """
    b = projector.background if background is None else background
    with torch.no_grad():
        return float(poisson_loss(projector, volume[None], image[None], _background_tensor(b, image)))


def finetune(model: nn.Module, image: torch.Tensor, background: Any = None, *, steps: int = 50, lr: float = 1e-3,
             tv: float = 1e-3, progress: Callable[[int, int, dict[str, float]], None] | None = None) -> FinetuneResult:
    """Fine-tune ``model`` (in place) on one frame ``image`` ``(Y, X)`` against the frame itself.

    loss = Poisson NLL per pixel of ``A(net(f)) + b`` against ``f`` (:func:`poisson_deviance`)
    + ``tv`` · (isotropic TV of ``net(f)``) / (number of pixels), with Adam at ``lr`` for ``steps`` steps.
    ``background`` ``None`` uses the projector's ``b``. Returns the model (in eval mode) and the history.
    """
    if image.ndim != 2:
        raise UserError(f"fine-tuning takes one frame (Y, X); got shape {tuple(image.shape)}")
    if steps < 0 or lr <= 0 or tv < 0:
        raise UserError(f"fine-tuning needs steps ≥ 0, lr > 0 and tv ≥ 0; got {steps}, {lr}, {tv}")
    P = model.projector
    b = _background_tensor(P.background if background is None else background, image)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=lr)
    history: list[dict[str, float]] = []
    model.train()
    for step in range(1, steps + 1):
        x = model(image[None], b)
        nll = poisson_loss(P, x, image[None], b)
        prior = total_variation(x) / image.numel()
        loss = nll + tv * prior
        if not bool(torch.isfinite(loss.detach())):
            raise UserError(f"the fine-tuning loss is {float(loss.detach())} at step {step}; lower the learning rate")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        record = {"step": step, "loss": float(loss.detach()), "nll": float(nll.detach()), "tv": float(prior.detach())}
        history.append(record)
        if progress is not None:
            progress(step, steps, record)
    model.eval()
    return FinetuneResult(model, history)
