"""From a raw light-field camera frame to the data the model needs.

A real frame has a lenslet pitch that is not a whole number of pixels, a small rotation and an
arbitrary offset (:mod:`lfdeconv.lenslets` measures and removes them). What is left for the
model is in this module:

* :func:`rectified_optics` — the optics of the *rectified* sensor: the effective pixel is
  ``pitch_um / N`` for ``N`` pixels per lenslet, so the simulated PSF follows the resampling.
* :func:`periodic_white_model` — what the model predicts for a white (uniform) sample, one period:
  the per-pixel "sensitivity" of the optics alone.
* :func:`sensor_gain` — the measured white image divided by that prediction: the part of the
  pixel sensitivity the wave-optics model does not know (vignetting, fill factor, lenslet
  apodization, pixel response). It enters the model as ``f = gain · (H g) + b``.
* :func:`estimate_background` — a constant camera offset ``b`` estimated from the frame itself,
  for cameras whose dark frame does not match the recording.

Images are ``(y, x)`` numpy arrays, stacks ``(t, y, x)``; intensities are in camera units (ADU).
"""
from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["rectified_optics", "periodic_white_model", "sensor_gain", "estimate_background"]


def rectified_optics(optics: Any, pixels_per_lenslet: int) -> Any:
    """Optics of the rectified sensor: ``pixels_per_lenslet`` effective pixels per lenslet pitch.

    Parameters
    ----------
    optics : :class:`lfdeconv.simulate.OpticsParams` of the camera (its ``pixel_um`` and relay may
        give a non-whole number of pixels per lenslet; that is what rectification removes).
    pixels_per_lenslet : ``N``, pixels per pitch after rectification (along x for a hex grid).

    Returns
    -------
    OpticsParams with ``pixel_um = pitch_um / N`` and ``relay_magnification = 1``.
    """
    n = int(pixels_per_lenslet)
    if n != pixels_per_lenslet or n < 2:
        raise ValueError(f"pixels_per_lenslet: a whole number >= 2, got {pixels_per_lenslet!r}")
    return optics.replace(pixel_um=optics.pitch_um / n, relay_magnification=1.0)


def _fold(values: np.ndarray, start: int, period: int, axis: int) -> np.ndarray:
    """Sum ``values`` along ``axis`` into ``period`` bins, element ``k`` going to ``(start + k) mod period``."""
    n = values.shape[axis]
    idx = (start + np.arange(n)) % period
    out_shape = list(values.shape)
    out_shape[axis] = period
    out = np.zeros(out_shape, dtype=np.float64)
    np.add.at(out, (slice(None),) * axis + (idx,), values)
    return out


def periodic_white_model(H: Any) -> np.ndarray:
    """The image of a uniform unit volume over ``H``'s depths, for one lenslet period.

    For an unbounded uniform volume ``g = 1`` the forward model gives a periodic image;
    pixel ``(Y, X)`` receives ``Σ_z Σ_{voxels} H[z, y mod n_y, x mod n_x, Y − y + c_t, X − x + c_s]``,
    which depends only on ``(Y mod n_y, X mod n_x)``.

    Parameters
    ----------
    H : PSF ``(n_z, n_y, n_x, n_t, n_s)`` (tensor or array).

    Returns
    -------
    ``(n_y, n_x)`` float64 array: the predicted white image of one period (image units per unit
    voxel value, summed over depths).
    """
    if hasattr(H, "detach"):
        H = H.detach().cpu().numpy()
    H = np.asarray(H)
    if H.ndim != 5:
        raise ValueError(f"H: expected (n_z, n_y, n_x, n_t, n_s), got shape {H.shape}")
    _, n_y, n_x, n_t, n_s = H.shape
    per_class = H.sum(axis=0, dtype=np.float64)  # (n_y, n_x, n_t, n_s)
    out = np.zeros((n_y, n_x))
    for cy in range(n_y):
        rows = _fold(per_class[cy], cy - n_t // 2, n_y, axis=1)  # (n_x, n_y, n_s)
        for cx in range(n_x):
            out += _fold(rows[cx], cx - n_s // 2, n_x, axis=1)
    return out


def sensor_gain(white: np.ndarray, H: Any, *, background: float | np.ndarray = 0.0,
                lit_fraction: float = 0.05) -> np.ndarray:
    """Per-pixel gain: the rectified white image over the model's white image, mean 1.

    Parameters
    ----------
    white : ``(Y, X)`` rectified white (radiometry) image with the lattice at index 0, in ADU.
    H : the PSF the reconstruction uses ``(n_z, n_y, n_x, n_t, n_s)``; its period must divide
        nothing in particular, the model is tiled over the image.
    background : camera offset of the white image (subtracted; a number or a ``(Y, X)`` image).
    lit_fraction : pixels whose model white is below this fraction of its maximum are given gain 0
        (the model says no light reaches them; the measured value there is noise or stray light).

    Returns
    -------
    ``(Y, X)`` float64 gain, ≥ 0, with mean 1 over the pixels with gain > 0.
    """
    white = np.asarray(white, dtype=np.float64)
    if white.ndim != 2:
        raise ValueError(f"white: expected one rectified image (y, x), got shape {white.shape}")
    model = periodic_white_model(H)
    n_y, n_x = model.shape
    Y, X = white.shape
    tiled = np.tile(model, (-(-Y // n_y), -(-X // n_x)))[:Y, :X]
    signal = white - background
    if not np.isfinite(signal).all():
        raise ValueError("white: holds NaN or Inf")
    if float(signal.max(initial=0.0)) <= 0:
        raise ValueError(f"white: no signal above the background ({float(np.max(white)):g} ≤ {np.max(background):g})")
    lit = tiled > lit_fraction * tiled.max()
    gain = np.zeros_like(signal)
    gain[lit] = np.clip(signal[lit], 0.0, None) / tiled[lit]
    mean = gain[lit].mean()
    if not mean > 0:
        raise ValueError("white: no light where the model expects it; is it the white image of this lattice?")
    return gain / mean


def estimate_background(frames: np.ndarray, percentile: float = 0.5) -> float:
    """A constant camera offset estimated from the frame(s): a low percentile of the values.

    For a sample that does not fill every pixel, the darkest pixels see the camera offset plus
    little light; a low percentile is a robust, slightly high estimate of the offset (it includes
    the out-of-focus haze, which the model cannot explain from the modelled depths anyway).

    Parameters
    ----------
    frames : ``(y, x)`` or ``(t, y, x)`` raw values (ADU), not dark-subtracted.
    percentile : the percentile (0–100) used, over all pixels of all frames.
    """
    arr = np.asarray(frames, dtype=np.float64)
    if arr.size == 0:
        raise ValueError("estimate_background: empty data")
    if not 0 <= percentile < 50:
        raise ValueError(f"percentile: between 0 and 50, got {percentile!r}")
    finite = arr[np.isfinite(arr)]
    if finite.size == 0:
        raise ValueError("estimate_background: the data hold no finite value")
    return float(np.percentile(finite, percentile))
