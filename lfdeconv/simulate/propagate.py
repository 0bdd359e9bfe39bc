"""Free-space propagation by the transfer-function (angular-spectrum) method, and pixel integration."""
from __future__ import annotations

import math
from typing import Union

import torch
import torch.nn.functional as F

Scalar = Union[float, torch.Tensor]


def transfer_function(
    n_y: int,
    n_x: int,
    dy_um: float,
    dx_um: float,
    *,
    distance_um: Scalar,
    wavelength_um: Scalar,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Angular-spectrum transfer function over ``distance_um`` in air, on an FFT frequency grid.

    ``exp(i·2π·d·(√(1/λ² − f²) − 1/λ))``: the constant phase ``2π d / λ`` is dropped (it does not
    change intensities) and the rest is written as ``−2π d f² / (1/λ + √(1/λ² − f²))`` so that it
    stays accurate in single precision. Evanescent frequencies are set to zero.

    Returns
    -------
    (n_y, n_x) complex tensor in ``torch.fft.fft2`` order.
    """
    fy = torch.fft.fftfreq(n_y, d=dy_um, dtype=dtype, device=device)
    fx = torch.fft.fftfreq(n_x, d=dx_um, dtype=dtype, device=device)
    f2 = fy[:, None] ** 2 + fx[None, :] ** 2
    inv_lambda = 1.0 / wavelength_um
    root2 = inv_lambda * inv_lambda - f2
    propagating = root2 > 0
    root = torch.sqrt(torch.clamp(root2, min=0.0))
    phase = -2.0 * math.pi * distance_um * f2 / (inv_lambda + root)
    amplitude = propagating.to(dtype)
    return torch.polar(amplitude, phase)


def propagate(field: torch.Tensor, transfer: torch.Tensor) -> torch.Tensor:
    """Propagate ``(..., N_y, N_x)`` complex fields with a transfer function ``(N_y, N_x)``."""
    return torch.fft.ifft2(torch.fft.fft2(field).mul_(transfer))


def pixel_intensity(field: torch.Tensor, oversampling: int, sample_area_um2: Scalar,
                    corrected: bool = True) -> torch.Tensor:
    """``|field|²`` integrated over pixels of ``oversampling × oversampling`` samples.

    The samples sit at the midpoints of ``q × q`` sub-cells. The plain midpoint rule has an error
    of order ``(pixel / q)²``; with ``corrected=True`` the Euler–Maclaurin end correction
    ``+δ²/24·[∂I]`` (first differences at the pixel's edges, along each axis) makes it fourth
    order. Samples beyond the array count as zero (the window edge is a guard band).

    Parameters
    ----------
    field : (..., P_y·q, P_x·q) complex, √(power / µm²).
    oversampling : ``q``.
    sample_area_um2 : area of one sample (µm²).
    corrected : apply the end correction.

    Returns
    -------
    (..., P_y, P_x) real, power per pixel.
    """
    q = int(oversampling)
    *lead, n_y, n_x = field.shape
    p_y, p_x = n_y // q, n_x // q
    intensity = field.real.square().addcmul_(field.imag, field.imag)
    by_rows = intensity.reshape(*lead, p_y, q, n_x)
    rows = by_rows.sum(dim=-2)                             # (..., P_y, N_x): over each pixel's sample rows
    cells = rows.reshape(*lead, p_y, p_x, q)
    pixels = cells.sum(dim=-1)
    if corrected:
        # Along y: first differences across each pixel's upper and lower edge, from the pixel's first
        # and last sample rows (summed over its columns) and its neighbours' (zero beyond the array).
        first = by_rows[..., 0, :].reshape(*lead, p_y, p_x, q).sum(dim=-1)
        last = by_rows[..., q - 1, :].reshape(*lead, p_y, p_x, q).sum(dim=-1)
        upper = F.pad(first[..., 1:, :], (0, 0, 0, 1)) - last                     # I[Pq+q] − I[Pq+q−1]
        lower = first - F.pad(last[..., :-1, :], (0, 0, 1, 0))                   # I[Pq] − I[Pq−1]
        pixels = pixels + (upper - lower) / 24.0
        # Along x: the same with the first and last sample columns (summed over the pixel's rows).
        first, last = cells[..., 0], cells[..., q - 1]
        upper = F.pad(first[..., 1:], (0, 1)) - last
        lower = first - F.pad(last[..., :-1], (1, 0))
        pixels = pixels + (upper - lower) / 24.0
    return pixels * sample_area_um2
