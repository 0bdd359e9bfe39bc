"""Gradient-based reconstruction: the volume as an ``nn.Parameter``, fitted with any ``torch.optim`` optimizer.

The objective for one image ``f`` with expected image ``μ = H g + b`` (the projector's
``forward``, background included) is

    J(g) = D(μ, f) + Σ_k λ_k R_k(g / s) / N_vox

* ``D`` is the data term, normalized so that it does not depend on the units of the data:

  - ``"poisson"``: ``[NLL(μ, f) − NLL(f, f)] / Σ f`` with ``NLL`` = :func:`poisson_nll`, that is
    the Poisson deviance (halved) per detected count. It is 0 for a perfect fit, and its
    gradient is ``Hᵀ(1 − f / μ) / Σ f``.
  - ``"least_squares"``: ``½‖μ − f‖² / (½‖f‖²)`` with :func:`least_squares`, the relative squared
    residual; its gradient is ``Hᵀ(μ − f) / (½‖f‖²)``.

* ``s`` is the reference scale of the volume: the constant *mean flux*
  ``s = Σ (f − b) / Σ Hᵀ1`` (the constant volume whose projection has as many counts as the data
  above the background; :func:`lfdeconv.reconstruct.start.mean_flux`, Richardson–Lucy's start
  too). The optimizer works on a dimensionless latent ``θ`` with ``g = s · φ(θ)``, so one
  learning rate suits data of any brightness: scaling the data by ``α`` scales ``s`` by ``α``
  and leaves the optimisation path of ``θ`` unchanged.
* ``R_k`` are the regularizers of :class:`RegularizerConfig` (TV, L1), evaluated on the
  dimensionless volume ``g / s`` and averaged over the ``N_vox`` voxels. In the units of the
  plain MAP problem ``NLL(μ, f) + β R(g)`` this is ``β = λ Σf / (s N_vox)``.

A batch ``(B, Y, X)`` is ``B`` independent problems: the objective is the sum of each image's
own normalized objective, so each volume gets exactly the gradient it would get alone (with an
element-wise optimizer such as Adam, batched and one-by-one runs agree).

Nonnegativity, ``φ``:

* ``"softplus"``: ``φ(θ) = log(1 + e^θ)``. Smooth and > 0; additive steps for bright voxels
  (``φ ≈ θ``), multiplicative near 0. Never exactly 0.
* ``"exp"`` (the default): ``φ(θ) = e^θ``. Multiplicative updates like Richardson–Lucy, so a
  fixed step size covers a large dynamic range quickly (Adam at lr 0.1 changes a voxel by at
  most about 10 % per step); > 0, never exactly 0; overflows first when the step is far too
  large (which the finiteness check reports).
* ``"square"``: ``φ(θ) = θ²``. Smooth, can reach 0; a voxel at exactly ``θ = 0`` has zero
  gradient and stays there (zeros in a given start volume are raised to a tiny value).
* ``"clamp"``: ``θ`` is projected onto ``θ ≥ 0`` after every optimizer step (projected
  gradient), and ``φ(θ) = max(θ, 0)`` so that trial points between projections (an L-BFGS line
  search) stay valid. Exact zeros are possible; the projection is not seen by the optimizer's
  state, which suits Adam and SGD better than L-BFGS.

Stability: every step checks the objective, the gradient and the new volume. On a non-finite
value the volume is put back to its state before that step and :class:`NonFiniteError` is raised
(it carries the history so far), so a learning rate that is far too large fails loudly, never
with a silent NaN volume.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Callable, Literal, NamedTuple, Union

import numpy as np
import torch
from torch import nn

from lfdeconv.projector.adaptive import AdaptiveGridProjector
from lfdeconv.projector.module import LightFieldProjector
from lfdeconv.reconstruct.data import prepare_image
from lfdeconv.reconstruct.losses import least_squares, poisson_nll
from lfdeconv.reconstruct.regularizers import RegularizerConfig, regularization_terms
from lfdeconv.reconstruct.start import mean_flux

Nonnegativity = Literal["softplus", "exp", "square", "clamp"]
DataLoss = Literal["poisson", "least_squares"]
NONNEGATIVITY: tuple[str, ...] = ("softplus", "exp", "square", "clamp")
DATA_LOSSES: tuple[str, ...] = ("poisson", "least_squares")

OptimizerFactory = Callable[[list[nn.Parameter]], torch.optim.Optimizer]
OptimizerSpec = Union[str, OptimizerFactory, torch.optim.Optimizer]
SchedulerFactory = Callable[[torch.optim.Optimizer], object]
#: ``callback(step, loss, model)``; return True to stop after this step.
Callback = Callable[[int, float, "GradientReconstruction"], Union[bool, None]]

#: Learning rates used when an optimizer is given by name without ``lr`` (for the latent ``θ``).
DEFAULT_LR: dict[str, float] = {"adam": 0.1, "adamw": 0.1, "nadam": 0.1, "radam": 0.1, "lbfgs": 1.0}

#: Smallest value of ``g / s`` a given start volume is raised to for the parametrizations that
#: cannot represent 0 (softplus, exp) or that stay stuck at 0 (square).
MIN_RELATIVE_START = 1e-6

__all__ = [
    "DATA_LOSSES",
    "DEFAULT_LR",
    "NONNEGATIVITY",
    "GradientHistory",
    "GradientReconstruction",
    "NonFiniteError",
    "Objective",
    "latent_from_volume",
    "make_optimizer",
    "mean_flux",
    "reconstruct_gradient",
    "volume_from_latent",
]


class NonFiniteError(FloatingPointError):
    """The objective, its gradient or the volume became NaN or Inf during a step.

    The model has been restored to its volume before that step. ``history`` holds the steps
    that completed (a :class:`GradientHistory` when raised from :meth:`GradientReconstruction.fit`).
    """

    def __init__(self, message: str, history: "GradientHistory | None" = None) -> None:
        super().__init__(message)
        self.history = history


class Objective(NamedTuple):
    """The objective and its parts (tensors; ``data`` and each regularization term are ``(B,)``)."""

    total: torch.Tensor
    data: torch.Tensor
    regularization: dict[str, torch.Tensor]


@dataclass
class GradientHistory:
    """What :meth:`GradientReconstruction.fit` did, step by step.

    ``loss[k]``, ``data_term[k]`` and ``lr[k]`` are the objective, its data part (summed over the
    batch) and the learning rate at the start of step ``k`` (before the update). ``final_loss``
    is the objective after the last step. ``iterations`` is the number of completed steps, and
    ``stop_reason`` says why the loop ended early ("" where it ran every step).
    ``notes`` records what was done to the data (dtype promotion, clamped pixels).
    The old names ``steps`` and ``stopped`` (``None`` for "") are deprecated read-only properties.
    """

    loss: list[float] = field(default_factory=list)
    data_term: list[float] = field(default_factory=list)
    lr: list[float] = field(default_factory=list)
    final_loss: float | None = None
    stop_reason: str = ""
    input_dtype: str = ""
    compute_dtype: str = ""
    notes: list[str] = field(default_factory=list)

    @property
    def iterations(self) -> int:
        """Completed optimizer steps (``len(loss)``)."""
        return len(self.loss)

    @property
    def steps(self) -> int:
        """Deprecated name of :attr:`iterations`."""
        warnings.warn("GradientHistory.steps is deprecated; use .iterations", DeprecationWarning, stacklevel=2)
        return self.iterations

    @property
    def stopped(self) -> str | None:
        """Deprecated: :attr:`stop_reason`, with ``None`` where the loop did not stop early."""
        warnings.warn("GradientHistory.stopped is deprecated; use .stop_reason", DeprecationWarning, stacklevel=2)
        return self.stop_reason or None


def __getattr__(name: str) -> object:
    """Deprecated module names: ``FitHistory`` is :class:`GradientHistory`."""
    if name == "FitHistory":
        warnings.warn("FitHistory is deprecated; use GradientHistory", DeprecationWarning, stacklevel=2)
        return GradientHistory
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# -- pure functions ------------------------------------------------------------------------------


def volume_from_latent(latent: torch.Tensor, nonnegativity: Nonnegativity) -> torch.Tensor:
    """``φ(θ)``: the dimensionless volume of a latent tensor (any shape) for one parametrization."""
    if nonnegativity == "softplus":
        return nn.functional.softplus(latent)
    if nonnegativity == "exp":
        return torch.exp(latent)
    if nonnegativity == "square":
        return latent * latent
    if nonnegativity == "clamp":
        return torch.relu(latent)  # = θ after the projection; also safe at trial points (L-BFGS line search)
    raise ValueError(f"unknown nonnegativity {nonnegativity!r}; choose one of {list(NONNEGATIVITY)}")


def latent_from_volume(relative: torch.Tensor, nonnegativity: Nonnegativity) -> torch.Tensor:
    """``φ⁻¹(u)`` for a dimensionless volume ``u ≥ 0`` (any shape).

    For softplus, exp and square, values below :data:`MIN_RELATIVE_START` are raised to it first
    (softplus and exp cannot represent 0, and square would keep a 0 voxel at 0 forever).
    """
    if nonnegativity == "clamp":
        return relative.clone()
    u = relative.clamp(min=MIN_RELATIVE_START)
    if nonnegativity == "softplus":
        return u + torch.log(-torch.expm1(-u))  # log(e^u − 1), stable for small and large u
    if nonnegativity == "exp":
        return torch.log(u)
    if nonnegativity == "square":
        return torch.sqrt(u)
    raise ValueError(f"unknown nonnegativity {nonnegativity!r}; choose one of {list(NONNEGATIVITY)}")


def make_optimizer(
    name: str, params: list[nn.Parameter], lr: float | None = None, **options: object
) -> torch.optim.Optimizer:
    """Build ``torch.optim.<name>`` (case-insensitive: ``"adam"``, ``"lbfgs"``, ``"sgd"``, ...).

    ``lr`` defaults to :data:`DEFAULT_LR` where listed (other optimizers need it). L-BFGS gets
    ``line_search_fn="strong_wolfe"`` unless ``options`` say otherwise.
    """
    classes = {n.lower(): getattr(torch.optim, n) for n in dir(torch.optim)}
    cls = classes.get(name.lower())
    if not (isinstance(cls, type) and issubclass(cls, torch.optim.Optimizer)) or cls is torch.optim.Optimizer:
        known = sorted(n for n, c in classes.items() if isinstance(c, type) and issubclass(c, torch.optim.Optimizer) and n != "optimizer")
        raise ValueError(f"unknown optimizer {name!r}; choose one of {known}")
    if lr is None:
        if name.lower() not in DEFAULT_LR:
            raise ValueError(f"optimizer {name!r} has no default learning rate here; give lr=...")
        lr = DEFAULT_LR[name.lower()]
    if cls is torch.optim.LBFGS:
        options = {"line_search_fn": "strong_wolfe", **options}
    return cls(params, lr=lr, **options)


# -- the module ----------------------------------------------------------------------------------


class GradientReconstruction(nn.Module):
    """A volume fitted to one image (or a batch) by minimising a normalized objective (module docstring).

    Parameters
    ----------
    projector : LightFieldProjector or AdaptiveGridProjector
        The model ``μ = H g + b`` (background included; on an adaptive grid the volume is packed,
        ``([B,] n)``, and no regularizer applies). It is used, not copied: it is not part
        of this module's state dict (checkpoints hold the volume, not the PSF) and ``.to()`` does
        not move it. The volume takes the projector's dtype and device.
    image : tensor or ndarray ``(Y, X)`` or ``(B, Y, X)``
        The measured counts, checked with :func:`prepare_image` (NaN, Inf and negative values are
        errors; float16, bfloat16 and integers are computed in the projector's dtype, and
        :attr:`notes` says so).
    loss : ``"poisson"`` (default) or ``"least_squares"``.
    nonnegativity : ``"exp"`` (default), ``"softplus"``, ``"square"`` or ``"clamp"``. ``"exp"`` is
        the default because bright sparse objects (beads, cells) lie orders of magnitude above
        the mean flux, which multiplicative steps reach in far fewer steps than additive ones.
    regularizer : RegularizerConfig, optional
        TV and L1 weights; default none.
    init : None, float, or tensor ``([B,] n_z, Y, X)``
        Start volume in volume units: None gives the constant mean flux :func:`mean_flux`; a
        number gives that constant; a tensor is used as given (it must be finite and ≥ 0).
    intensity_floor : float
        For the Poisson term, ``μ + ε`` is used with ``ε = intensity_floor · mean(f)`` per image,
        so that a model that reaches 0 where counts were recorded keeps a finite loss and a
        strong push upwards instead of ``inf``. At the default 1e-6 this is far below the
        shot noise; 0 switches it off.
    clamp_negative : passed to :func:`prepare_image`.

    Attributes
    ----------
    latent : nn.Parameter, the shape of the volume ``([B,] n_z, Y, X)``; the optimizer's variable.
    data : buffer, the prepared image ``(B, Y, X)`` (not saved in the state dict).
    scale : buffer ``(B, 1, 1, 1)``, the reference scale ``s`` (not saved; derived from the data).
    input_dtype, compute_dtype, notes : what :func:`prepare_image` did.
    """

    def __init__(
        self,
        projector: LightFieldProjector | AdaptiveGridProjector,
        image: torch.Tensor | np.ndarray,
        *,
        loss: DataLoss = "poisson",
        nonnegativity: Nonnegativity = "exp",
        regularizer: RegularizerConfig | None = None,
        init: float | torch.Tensor | np.ndarray | None = None,
        intensity_floor: float = 1e-6,
        clamp_negative: bool = False,
    ) -> None:
        super().__init__()
        if not isinstance(projector, (LightFieldProjector, AdaptiveGridProjector)):
            raise TypeError(f"projector must be a LightFieldProjector or AdaptiveGridProjector, got {type(projector).__name__}")
        if isinstance(projector, AdaptiveGridProjector) and regularizer is not None and regularization_terms(
                torch.zeros(1, 1, 1, 1), regularizer):
            raise ValueError("regularizer: TV and L1 act on one (n_z, Y, X) grid; an adaptive grid has several (set them to 0)")
        if loss not in DATA_LOSSES:
            raise ValueError(f"unknown loss {loss!r}; choose one of {list(DATA_LOSSES)}")
        if nonnegativity not in NONNEGATIVITY:
            raise ValueError(f"unknown nonnegativity {nonnegativity!r}; choose one of {list(NONNEGATIVITY)}")
        if not (intensity_floor >= 0 and math.isfinite(intensity_floor)):
            raise ValueError(f"intensity_floor must be a finite number ≥ 0, got {intensity_floor}")
        # a plain attribute, not a submodule: the PSF is neither copied nor saved with the volume
        object.__setattr__(self, "projector", projector)
        self.loss_name: DataLoss = loss
        self.nonnegativity: Nonnegativity = nonnegativity
        self.regularizer = regularizer if regularizer is not None else RegularizerConfig()
        self.intensity_floor = float(intensity_floor)
        self.batched = False
        self.register_buffer("data", None, persistent=False)
        self.register_buffer("scale", None, persistent=False)
        self.set_data(image, clamp_negative=clamp_negative)
        self.latent = nn.Parameter(self._initial_latent(init))

    # -- data ----------------------------------------------------------------------------------
    def set_data(self, image: torch.Tensor | np.ndarray, *, clamp_negative: bool = False) -> None:
        """(Re)set the measured image; the volume is kept (a new image must have the same shape).

        Computes the buffers derived from the data: ``data`` ``(B, Y, X)``, ``scale`` ``s``
        ``(B, 1, 1, 1)``, and the normalizers of the data term. The new data give a new ``s``, so
        the latent is re-expressed in it (in place: an optimizer built on it stays usable) so that
        :meth:`volume` is unchanged, up to rounding and :data:`MIN_RELATIVE_START`.
        """
        P = self.projector
        prepared = prepare_image(image, dtype=P.dtype, device=P.device, clamp_negative=clamp_negative)
        f = prepared.image
        batched = f.ndim == 3
        f = f if batched else f[None]
        if self.data is not None and (tuple(f.shape) != tuple(self.data.shape) or batched != self.batched):
            raise ValueError(
                f"new image has shape {tuple(prepared.image.shape)} but this reconstruction was built for "
                f"{tuple(self.data.shape) if self.batched else tuple(self.data.shape[1:])}; build a new GradientReconstruction"
            )
        counts = f.to(torch.float64).flatten(1).sum(1)
        if bool((counts <= 0).any()):
            empty = [int(i) for i in torch.nonzero(counts <= 0).flatten()]
            raise ValueError(f"image{'s' if len(empty) > 1 else ''} {empty if batched else ''} hold no counts (all zeros); "
                             "there is nothing to reconstruct")
        previous_volume = self.volume().detach() if "latent" in self._parameters else None
        self.batched = batched
        self.input_dtype = prepared.input_dtype
        self.compute_dtype = prepared.compute_dtype
        self.notes: list[str] = []
        if prepared.input_dtype != str(prepared.compute_dtype).replace("torch.", ""):
            self.notes.append(f"data of dtype {prepared.input_dtype} were computed in "
                              f"{str(prepared.compute_dtype).replace('torch.', '')}")
        if prepared.clamped_pixels:
            self.notes.append(f"{prepared.clamped_pixels} negative pixel(s) were set to 0 (clamp_negative=True)")
        self.data = f
        self.scale = mean_flux(P, f).to(P.dtype).view(-1, *(1,) * len(P.volume_shape(f.shape)))
        if previous_volume is not None:
            s = self.scale if self.batched else self.scale[0]
            with torch.no_grad():
                self.latent.copy_(latent_from_volume(previous_volume / s, self.nonnegativity))
        self._floor = (self.intensity_floor * counts / (f.shape[-2] * f.shape[-1])).to(P.dtype).view(-1, 1, 1)
        if self.loss_name == "poisson":
            self._data_offset = poisson_nll(f, f, reduce_dims=(-2, -1))  # NLL of the perfect model
            self._data_norm = counts
        else:
            self._data_offset = torch.zeros_like(counts)
            self._data_norm = 0.5 * (f.to(torch.float64) ** 2).flatten(1).sum(1)

    def _volume_shape(self) -> tuple[int, ...]:
        B = self.data.shape[0]
        volume_shape = self.projector.volume_shape(self.data.shape)
        return (B,) + volume_shape if self.batched else volume_shape

    def _initial_latent(self, init: float | torch.Tensor | np.ndarray | None) -> torch.Tensor:
        shape = self._volume_shape()
        P = self.projector
        s = self.scale if self.batched else self.scale[0]
        if init is None:
            relative = torch.ones(shape, dtype=P.dtype, device=P.device)
        elif isinstance(init, (int, float)):
            if not (math.isfinite(init) and init >= 0):
                raise ValueError(f"init must be a finite number ≥ 0, got {init}")
            relative = torch.full(shape, float(init), dtype=P.dtype, device=P.device) / s
        else:
            g0 = torch.as_tensor(init).to(dtype=P.dtype, device=P.device)
            if tuple(g0.shape) != shape:
                raise ValueError(f"init has shape {tuple(g0.shape)}; the volume for this image is {shape}")
            if not bool(torch.isfinite(g0).all()) or bool((g0 < 0).any()):
                raise ValueError("init must be finite and nonnegative everywhere")
            relative = g0.detach() / s
        return latent_from_volume(relative, self.nonnegativity)

    # -- model ---------------------------------------------------------------------------------
    def _latent_batched(self) -> torch.Tensor:
        return self.latent if self.batched else self.latent[None]

    def volume(self) -> torch.Tensor:
        """The current volume ``g = s · φ(θ)``, ``([B,] n_z, Y, X)``, in volume units (differentiable)."""
        g = self.scale * volume_from_latent(self._latent_batched(), self.nonnegativity)
        return g if self.batched else g[0]

    def expected_image(self) -> torch.Tensor:
        """``μ = H g + b`` for the current volume, ``([B,] Y, X)``, in counts (differentiable)."""
        return self.projector(self.volume(), tuple(self.data.shape[-2:]))

    def objective(self) -> Objective:
        """The objective ``J`` (float64 scalar, summed over the batch) and its parts, each ``(B,)``."""
        g = self.scale * volume_from_latent(self._latent_batched(), self.nonnegativity)
        mu = self.projector(g, tuple(self.data.shape[-2:]))
        if self.loss_name == "poisson":
            if self.intensity_floor > 0:
                mu = mu + self._floor
            raw = poisson_nll(mu, self.data, reduce_dims=(-2, -1))
        else:
            raw = least_squares(mu, self.data, reduce_dims=(-2, -1)).to(torch.float64)
        data = (raw - self._data_offset) / self._data_norm
        n_voxels = g[0].numel()
        reg = {name: value.to(torch.float64) / n_voxels
               for name, value in regularization_terms(g / self.scale, self.regularizer, per_volume=True).items()}
        total = data.sum() + sum((v.sum() for v in reg.values()), torch.zeros((), dtype=torch.float64, device=data.device))
        return Objective(total, data, reg)

    def forward(self) -> torch.Tensor:
        """The objective ``J`` as a scalar (so ``model()`` is the loss to minimise)."""
        return self.objective().total

    # -- optimisation --------------------------------------------------------------------------
    def _assert_finite_volume(self, what: str) -> None:
        with torch.no_grad():
            ok = bool(torch.isfinite(self.latent).all()) and bool(torch.isfinite(self.volume()).all())
        if not ok:
            raise _StepFailure(f"the volume became non-finite {what}")

    def step(self, optimizer: torch.optim.Optimizer) -> Objective:
        """One optimizer step on the objective (with a closure, so L-BFGS works too).

        Returns the objective *before* the update (detached). For ``"clamp"`` the latent is
        projected onto ``θ ≥ 0`` after the step.

        Raises
        ------
        NonFiniteError
            If the objective, its gradient or the updated volume is NaN or Inf. The volume is
            restored to what it was before the step; rebuild the optimizer before continuing
            (its state may hold non-finite values).
        """
        before = self.latent.detach().clone()
        first: list[Objective] = []

        def closure() -> torch.Tensor:
            optimizer.zero_grad()
            with torch.enable_grad():
                obj = self.objective()
                if not bool(torch.isfinite(obj.total)):
                    raise _StepFailure(f"the objective is {float(obj.total.detach())}")
                obj.total.backward()
            if not bool(torch.isfinite(self.latent.grad).all()):
                raise _StepFailure("the gradient of the objective is non-finite")
            if not first:
                first.append(Objective(obj.total.detach(), obj.data.detach(),
                                       {k: v.detach() for k, v in obj.regularization.items()}))
            return obj.total.detach()

        lr = _current_lr(optimizer)
        try:
            optimizer.step(closure)
            if self.nonnegativity == "clamp":
                with torch.no_grad():
                    self.latent.clamp_(min=0)
            self._assert_finite_volume("after the update")
        except _StepFailure as exc:
            with torch.no_grad():
                self.latent.copy_(before)
            raise NonFiniteError(
                f"non-finite values: {exc} (optimizer {type(optimizer).__name__}, learning rate {lr:g}). "
                "The optimisation diverged; the volume was restored to its state before this step. "
                "Lower the learning rate (or use nonnegativity='softplus' rather than 'exp') and "
                "build a new optimizer before continuing."
            ) from None
        if not first:  # an optimizer that never called the closure
            raise RuntimeError(f"{type(optimizer).__name__}.step did not evaluate the closure; it cannot be used here")
        return first[0]

    def fit(
        self,
        steps: int,
        optimizer: OptimizerSpec = "adam",
        *,
        lr: float | None = None,
        optimizer_options: dict | None = None,
        scheduler: SchedulerFactory | None = None,
        callback: Callback | None = None,
        progress: bool = False,
    ) -> GradientHistory:
        """Run ``steps`` optimizer steps and return the :class:`GradientHistory`.

        Parameters
        ----------
        steps : number of calls of ``optimizer.step`` (for L-BFGS each may do up to ``max_iter``
            iterations).
        optimizer : a name for :func:`make_optimizer` (``"adam"``, ``"lbfgs"``, ...), a factory
            ``params -> Optimizer``, or an optimizer already built on ``[self.latent]``.
        lr, optimizer_options : for a named optimizer.
        scheduler : optional factory ``optimizer -> torch.optim.lr_scheduler`` object, stepped after
            every step (``ReduceLROnPlateau`` gets the loss).
        callback : ``callback(step, loss, model)`` after every step; return True to stop.
        progress : show a tqdm progress bar.

        Raises
        ------
        NonFiniteError
            As :meth:`step`; ``exc.history`` holds the completed steps and the volume is the last
            finite one.
        """
        if steps < 0:
            raise ValueError(f"steps must be ≥ 0, got {steps}")
        opt = self._build_optimizer(optimizer, lr, optimizer_options or {})
        sched = scheduler(opt) if scheduler is not None else None
        history = GradientHistory(input_dtype=self.input_dtype, compute_dtype=str(self.compute_dtype).replace("torch.", ""),
                                  notes=list(self.notes))
        from tqdm.auto import tqdm

        for k in tqdm(range(steps), disable=not progress, desc="gradient reconstruction"):
            lr_now = _current_lr(opt)
            try:
                obj = self.step(opt)
            except NonFiniteError as exc:
                history.stop_reason = f"stopped at step {k}: {exc}"
                exc.history = history
                raise
            loss = float(obj.total)
            history.loss.append(loss)
            history.data_term.append(float(obj.data.sum()))
            history.lr.append(lr_now)
            if sched is not None:
                if isinstance(sched, torch.optim.lr_scheduler.ReduceLROnPlateau):
                    sched.step(loss)
                else:
                    sched.step()
            if callback is not None and callback(k, loss, self):
                history.stop_reason = f"callback asked to stop after step {k}"
                break
        with torch.no_grad():
            history.final_loss = float(self.objective().total)
        return history

    def _build_optimizer(self, spec: OptimizerSpec, lr: float | None, options: dict) -> torch.optim.Optimizer:
        if isinstance(spec, torch.optim.Optimizer):
            held = {id(p) for group in spec.param_groups for p in group["params"]}
            if id(self.latent) not in held:
                raise ValueError("the optimizer does not hold this reconstruction's latent; build it on model.parameters()")
            return spec
        if isinstance(spec, str):
            return make_optimizer(spec, [self.latent], lr, **options)
        if callable(spec):
            opt = spec([self.latent])
            if not isinstance(opt, torch.optim.Optimizer):
                raise TypeError(f"the optimizer factory returned {type(opt).__name__}, not a torch.optim.Optimizer")
            return opt
        raise TypeError(f"optimizer must be a name, a factory or a torch.optim.Optimizer, got {type(spec).__name__}")

    def extra_repr(self) -> str:
        return (f"volume={self._volume_shape()}, loss={self.loss_name}, nonnegativity={self.nonnegativity}, "
                f"regularizer={self.regularizer}")


class _StepFailure(Exception):
    """Internal: a non-finite value inside a step (turned into NonFiniteError)."""


def _current_lr(optimizer: torch.optim.Optimizer) -> float:
    return float(optimizer.param_groups[0].get("lr", float("nan")))


def reconstruct_gradient(
    projector: LightFieldProjector,
    image: torch.Tensor | np.ndarray,
    steps: int = 200,
    optimizer: OptimizerSpec = "adam",
    *,
    lr: float | None = None,
    callback: Callback | None = None,
    **model_options: object,
) -> tuple[torch.Tensor, GradientHistory]:
    """Build a :class:`GradientReconstruction`, fit it, and return ``(volume, history)``.

    ``model_options`` go to :class:`GradientReconstruction` (``loss``, ``nonnegativity``,
    ``regularizer``, ``init``, ...). The volume is detached, ``([B,] n_z, Y, X)``.
    """
    model = GradientReconstruction(projector, image, **model_options)
    history = model.fit(steps, optimizer, lr=lr, callback=callback)
    return model.volume().detach(), history
