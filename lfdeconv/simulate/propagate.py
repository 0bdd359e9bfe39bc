"""Free-space propagation by the transfer-function (angular-spectrum) method, and pixel integration."""
from __future__ import annotations

import math
from typing import Union

import torch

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


def pixel_intensity(field: torch.Tensor, oversampling: int, sample_area_um2: Scalar) -> torch.Tensor:
    """``|field|²`` integrated over pixels of ``oversampling × oversampling`` samples.

    Parameters
    ----------
    field : (..., P_y·q, P_x·q) complex, √(power / µm²).

    Returns
    -------
    (..., P_y, P_x) real, power per pixel.
    """
    q = int(oversampling)
    *lead, n_y, n_x = field.shape
    parts = torch.view_as_real(field).reshape(*lead, n_y // q, q, n_x // q, q * 2)
    return parts.square().sum(dim=(-3, -1)) * sample_area_um2


def integrate_pixels(intensity: torch.Tensor, oversampling: int, sample_area_um2: Scalar) -> torch.Tensor:
    """Integrate an intensity sampled ``oversampling`` times per pixel along each axis.

    Parameters
    ----------
    intensity : (..., P_y·q, P_x·q) power per µm².
    oversampling : samples per pixel per axis, ``q``.
    sample_area_um2 : area of one sample (µm²).

    Returns
    -------
    (..., P_y, P_x) power per pixel.
    """
    q = int(oversampling)
    *lead, n_y, n_x = intensity.shape
    blocks = intensity.reshape(*lead, n_y // q, q, n_x // q, q)
    return blocks.sum(dim=(-3, -1)) * sample_area_um2
