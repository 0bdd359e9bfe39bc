"""Fit optical parameters to a measured light-field PSF by gradient descent through the simulator.

The simulator (:func:`lfdeconv.simulate.simulate_psf`) is written in torch, so the PSF is
differentiable in the continuous optical parameters (:data:`~lfdeconv.simulate.DIFFERENTIABLE_PARAMETERS`:
defocus offset, NA, lenslet pitch, focal lengths, magnification, wavelength, immersion index).
:func:`fit_psf` minimizes the relative squared error between the simulated and the measured ``H``
with L-BFGS over the chosen parameters, each on its own natural scale.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping, Sequence, Union

import torch

from lfdeconv.simulate import (
    DIFFERENTIABLE_PARAMETERS,
    OpticsParams,
    SimulatedPSF,
    load_optics,
    required_oversampling,
    simulate_psf,
)

__all__ = ["FitResult", "fit_psf"]


@dataclass(frozen=True)
class FitResult:
    """Outcome of :func:`fit_psf`.

    Attributes
    ----------
    values : fitted value of each fitted parameter (µm for lengths).
    optics : ``params0`` with the fitted values (a fitted ``pitch_um`` that is not a whole number of
        pixels cannot be stored in a validated :class:`OpticsParams`; it stays in ``values`` only).
    loss : final relative squared error ``‖s·H_sim − H_meas‖² / ‖H_meas‖²``.
    scale : intensity scale ``s`` (1 unless ``fit_scale``).
    history : loss after each L-BFGS outer step.
    evaluations : simulations run (each with its gradient).
    """

    values: dict[str, float]
    optics: OpticsParams
    loss: float
    scale: float
    history: tuple[float, ...]
    evaluations: int


def _natural_scale(name: str, optics: OpticsParams) -> float:
    """Step size that changes the PSF by a comparable amount for every parameter."""
    if name == "defocus_offset_um":
        return optics.immersion_index * optics.wavelength_um / optics.na ** 2
    if name == "microlens_distance_um":
        return 0.01 * optics.sensor_distance_um
    return 0.01 * float(getattr(optics, name))


def fit_psf(
    measured: Union[torch.Tensor, SimulatedPSF],
    params0: Union[OpticsParams, str, Mapping[str, Any]],
    depths_um: Sequence[float] | None = None,
    *,
    fit: Sequence[str] = ("defocus_offset_um",),
    steps: int = 10,
    max_evaluations: int = 60,
    fit_scale: bool = False,
    tolerance: float = 1e-12,
    oversampling: int | None = None,
    dtype: torch.dtype = torch.float64,
) -> FitResult:
    """Fit optical parameters so that the simulated PSF matches ``measured``.

    Parameters
    ----------
    measured : (n_z, n_y, n_x, n_t, n_s) PSF in the layout of docs/theory.md#layout (odd kernel sizes), or a
        :class:`SimulatedPSF` (its depths are used when ``depths_um`` is ``None``).
    params0 : starting optics (fixed parameters keep these values); the period must match ``measured``.
    depths_um : (n_z,) nominal depths of the measured slices (µm, object space).
    fit : names of the parameters to fit (from ``DIFFERENTIABLE_PARAMETERS``).
    steps : L-BFGS outer iterations.
    max_evaluations : bound on simulations per outer iteration.
    fit_scale : also fit one intensity scale in closed form (for PSFs in arbitrary units).
    tolerance : stop when the loss changes by less than this between outer iterations.
    oversampling : passed to :func:`simulate_psf`; ``None`` fixes the default sampling of ``params0``
        for the whole fit (re-choosing it per evaluation as NA, M, λ or f move would make the loss
        jump where the sample count changes).
    dtype : computation dtype.

    Returns
    -------
    FitResult
    """
    optics = load_optics(params0)
    if isinstance(measured, SimulatedPSF):
        depths_um = measured.depths_um if depths_um is None else depths_um
        target = measured.H
    else:
        target = measured
    if depths_um is None:
        raise ValueError("depths_um: needed unless measured is a SimulatedPSF")
    target = torch.as_tensor(target).to(dtype)
    if target.ndim != 5 or tuple(target.shape[1:3]) != optics.period or len(depths_um) != target.shape[0]:
        raise ValueError(f"measured: shape {tuple(target.shape)} does not match {len(depths_um)} depths and "
                         f"the period {optics.period} of params0")
    names = list(dict.fromkeys(fit))
    unknown = [n for n in names if n not in DIFFERENTIABLE_PARAMETERS]
    if unknown or not names:
        raise ValueError(f"fit: {unknown or names} must be a non-empty subset of {list(DIFFERENTIABLE_PARAMETERS)}")
    if oversampling is None:
        oversampling = required_oversampling(optics)
    start = {n: float(optics.sensor_distance_um if n == "microlens_distance_um" else getattr(optics, n)) for n in names}
    scales = {n: _natural_scale(n, optics) for n in names}
    unit = torch.zeros(len(names), dtype=dtype, requires_grad=True)
    kernel_shape = (int(target.shape[-2]), int(target.shape[-1]))
    target_norm2 = float((target * target).sum())
    evaluations = 0
    last_scale = 1.0

    def values_of(u: torch.Tensor) -> dict[str, torch.Tensor]:
        return {n: start[n] + scales[n] * u[i] for i, n in enumerate(names)}

    def objective() -> torch.Tensor:
        nonlocal evaluations, last_scale
        evaluations += 1
        H = simulate_psf(optics, list(depths_um), kernel_shape=kernel_shape, oversampling=oversampling,
                         overrides=values_of(unit), dtype=dtype).H
        if fit_scale:
            scale = (H * target).sum() / (H * H).sum()
            last_scale = float(scale.detach())
            H = H * scale
        return ((H - target) ** 2).sum() / target_norm2

    optimizer = torch.optim.LBFGS([unit], lr=1.0, max_iter=max_evaluations // 2 or 1,
                                  max_eval=max_evaluations, line_search_fn="strong_wolfe",
                                  tolerance_grad=1e-14, tolerance_change=1e-16, history_size=10)

    def closure() -> torch.Tensor:
        optimizer.zero_grad()
        loss = objective()
        loss.backward()
        return loss

    history: list[float] = []
    for _ in range(steps):
        loss = float(optimizer.step(closure).detach())
        history.append(loss)
        if len(history) > 1 and abs(history[-2] - history[-1]) < tolerance:
            break
    with torch.no_grad():
        final = float(objective())
    fitted = {n: float(v.detach()) for n, v in values_of(unit).items()}
    storable = {n: v for n, v in fitted.items() if n != "pitch_um"}
    if "microlens_distance_um" in storable and optics.microlens_distance_um is None:
        storable["microlens_distance_um"] = storable["microlens_distance_um"]
    return FitResult(values=fitted, optics=dataclasses.replace(optics, **storable), loss=final,
                     scale=last_scale, history=tuple(history), evaluations=evaluations)
