"""The microlens array's phase: square or hexagonal lattices of thin, fill-factor-one lenslets.

Every point of the native image plane belongs to its nearest lenslet (a square cell on a square
grid, a hexagonal Voronoi cell on a hexagonal grid) and receives the thin-lens phase
``−π·d² / (λ·f)``, where ``d`` is its distance to that lenslet's centre. Neighbouring lenslets
meet where their phases agree, so the mask has no piston steps.

Lattice positions are in µm in the sensor / NIP plane, measured from the centre of pixel (0, 0).
The lattice starts at pixel 0 (docs/theory.md#layout): the *origin lenslet*'s cell spans pixels ``0 … n − 1``,
so its centre is at ``((n_y − 1)/2, (n_x − 1)/2)`` pixels (a pixel centre for odd periods, a pixel
edge for even ones). A square lattice repeats with the pitch along both axes. A hexagonal lattice
has rows along x: two rectangular sub-lattices of spacing ``(√3·pitch, pitch)``, the second
shifted by ``(√3·pitch / 2, pitch / 2)``.
"""
from __future__ import annotations

import math
from typing import Union

import torch

Scalar = Union[float, torch.Tensor]


def _plain(value: Scalar) -> float:
    return float(value.detach()) if isinstance(value, torch.Tensor) else float(value)


def nearest_offset(position_um: torch.Tensor, origin_um: float, spacing_um: Scalar) -> torch.Tensor:
    """Signed offset from the nearest lattice site ``origin + k·spacing`` (1-D)."""
    index = torch.round((position_um.detach() - origin_um) / _plain(spacing_um))
    return position_um - origin_um - index * spacing_um


def squared_distance_to_lenslet(
    y_um: torch.Tensor,
    x_um: torch.Tensor,
    *,
    pitch_um: Scalar,
    grid: str,
    origin_um: tuple[float, float],
) -> torch.Tensor:
    """Squared distance (µm²) of each sample to the centre of the lenslet that covers it.

    Parameters
    ----------
    y_um : (B, N_y) sample rows (absolute positions, µm).
    x_um : (B, N_x) sample columns.
    pitch_um : lenslet pitch (nearest-neighbour distance); a tensor keeps gradients.
    grid : ``"square"`` or ``"hex"``.
    origin_um : centre of the origin lenslet ``(y, x)``.

    Returns
    -------
    (B, N_y, N_x) real tensor.
    """
    y0, x0 = origin_um
    if grid == "square":
        dy = nearest_offset(y_um, y0, pitch_um)
        dx = nearest_offset(x_um, x0, pitch_um)
        return dy[:, :, None] ** 2 + dx[:, None, :] ** 2
    if grid != "hex":
        raise ValueError(f"grid: {grid!r} is not 'square' or 'hex'")
    row_spacing = math.sqrt(3.0) * pitch_um
    dya = nearest_offset(y_um, y0, row_spacing)
    dxa = nearest_offset(x_um, x0, pitch_um)
    dyb = nearest_offset(y_um, y0 + 0.5 * _plain(row_spacing), row_spacing)
    dxb = nearest_offset(x_um, x0 + 0.5 * _plain(pitch_um), pitch_um)
    # Keep the sub-lattice B origin differentiable in the pitch as well.
    if isinstance(pitch_um, torch.Tensor):
        dyb = dyb - 0.5 * (row_spacing - _plain(row_spacing))
        dxb = dxb - 0.5 * (pitch_um - _plain(pitch_um))
    d2a = dya[:, :, None] ** 2 + dxa[:, None, :] ** 2
    d2b = dyb[:, :, None] ** 2 + dxb[:, None, :] ** 2
    return torch.minimum(d2a, d2b)


def microlens_transmittance(
    y_um: torch.Tensor,
    x_um: torch.Tensor,
    *,
    pitch_um: Scalar,
    f_microlens_um: Scalar,
    wavelength_um: Scalar,
    grid: str,
    origin_um: tuple[float, float],
) -> torch.Tensor:
    """Complex transmittance ``exp(−iπ d² / (λ f))`` of the array on a batch of sample grids.

    Shapes as in :func:`squared_distance_to_lenslet`; returns (B, N_y, N_x) complex.
    """
    d2 = squared_distance_to_lenslet(y_um, x_um, pitch_um=pitch_um, grid=grid, origin_um=origin_um)
    phase = (-math.pi) * d2 / (wavelength_um * f_microlens_um)
    return torch.polar(torch.ones_like(phase), phase)


def square_microlens_factors(
    y_um: torch.Tensor,
    x_um: torch.Tensor,
    *,
    pitch_um: Scalar,
    f_microlens_um: Scalar,
    wavelength_um: Scalar,
    origin_um: tuple[float, float],
) -> tuple[torch.Tensor, torch.Tensor]:
    """Separable factors of a square array's transmittance: ``T[b, i, j] = t_y[b, i]·t_x[b, j]``.

    Shapes: ``y_um`` (B, N_y) and ``x_um`` (B, N_x) in, (B, N_y) and (B, N_x) complex out.
    """
    scale = (-math.pi) / (wavelength_um * f_microlens_um)
    dy = nearest_offset(y_um, origin_um[0], pitch_um)
    dx = nearest_offset(x_um, origin_um[1], pitch_um)
    phase_y, phase_x = scale * dy * dy, scale * dx * dx
    return (torch.polar(torch.ones_like(phase_y), phase_y), torch.polar(torch.ones_like(phase_x), phase_x))


def lenslet_half_extent_um(pitch_um: float, grid: str) -> tuple[float, float]:
    """Largest ``(|dy|, |dx|)`` from a lenslet centre inside its cell (µm)."""
    if grid == "square":
        return (pitch_um / 2.0, pitch_um / 2.0)
    return (pitch_um / math.sqrt(3.0), pitch_um / 2.0)


def lenslet_circumradius_um(pitch_um: float, grid: str) -> float:
    """Largest distance from a lenslet centre to a point of its cell (µm)."""
    return pitch_um / math.sqrt(2.0) if grid == "square" else pitch_um / math.sqrt(3.0)
