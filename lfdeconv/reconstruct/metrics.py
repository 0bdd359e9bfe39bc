"""Quality of a reconstructed volume against ground truth (scikit-image metrics)."""
from __future__ import annotations

from typing import Mapping

import numpy as np

__all__ = ["volume_metrics", "metrics_summary", "plane_correlations", "bin_lateral", "match_grid"]


def volume_metrics(truth: np.ndarray, estimate: np.ndarray) -> dict[str, float]:
    """PSNR (dB, data range of the truth), SSIM (mean over depth planes) and NRMSE of ``(n_z, Y, X)`` volumes.

    NRMSE is ``‖estimate − truth‖ / ‖truth‖`` (Frobenius norms over the whole volume): 0 is perfect,
    1 is as far off as an all-zero volume. PSNR compares the mean squared error, averaged over all
    voxels, with the truth's peak, so in a sparse volume (a few beads) the many empty voxels dilute
    the error and PSNR looks good; NRMSE compares the error with the truth itself and is not
    diluted. Report both.

    SSIM uses a window of 7 pixels, or the largest odd size the planes allow; planes smaller than
    3 × 3 have no SSIM window, and ``ssim`` is then NaN.
    """
    from skimage.metrics import peak_signal_noise_ratio, structural_similarity

    truth = np.asarray(truth, dtype=np.float64)
    estimate = np.asarray(estimate, dtype=np.float64)
    if truth.shape != estimate.shape:
        raise ValueError(f"truth {truth.shape} and estimate {estimate.shape} differ in shape")
    if truth.ndim != 3:
        raise ValueError(f"volumes must be (n_z, Y, X); got {truth.ndim}-D shape {truth.shape}")
    data_range = float(truth.max() - truth.min()) or 1.0
    psnr = float(peak_signal_noise_ratio(truth, estimate, data_range=data_range))
    win = min(7, *(s if s % 2 else s - 1 for s in truth.shape[1:]))
    if win < 3:
        ssim = float("nan")
    else:
        ssim = float(
            np.mean([structural_similarity(t, e, data_range=data_range, win_size=win) for t, e in zip(truth, estimate)])
        )
    nrmse = float(np.linalg.norm(estimate - truth) / (np.linalg.norm(truth) or 1.0))
    return {"psnr_db": psnr, "ssim": ssim, "nrmse": nrmse}


def metrics_summary(metrics: Mapping[str, float]) -> str:
    """One line for people: the :func:`volume_metrics` numbers, with what PSNR and NRMSE measure."""
    return (f"PSNR {metrics['psnr_db']:.2f} dB (error against the truth's peak; higher is better), "
            f"SSIM {metrics['ssim']:.3f}, NRMSE {metrics['nrmse']:.3f} (‖reconstruction − truth‖ / ‖truth‖; "
            "0 is perfect, 1 no better than an empty volume)")


def plane_correlations(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pearson correlation of each plane pair of two ``(n_z, Y, X)`` volumes: ``(n_z,)`` in [−1, 1].

    A constant plane has no correlation; it gives NaN.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 3:
        raise ValueError(f"volumes must be (n_z, Y, X) of one shape; got {a.shape} and {b.shape}")
    a = a - a.mean(axis=(1, 2), keepdims=True)
    b = b - b.mean(axis=(1, 2), keepdims=True)
    den = np.sqrt((a * a).sum(axis=(1, 2)) * (b * b).sum(axis=(1, 2)))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, (a * b).sum(axis=(1, 2)) / np.where(den > 0, den, 1.0), np.nan)


def bin_lateral(volume: np.ndarray, factor: int) -> np.ndarray:
    """Sum ``factor × factor`` blocks of each plane of ``(n_z, Y, X)`` (the edges that do not fill a block are dropped)."""
    v = np.asarray(volume, dtype=np.float64)
    if factor < 1:
        raise ValueError(f"factor: a whole number >= 1, got {factor}")
    n_z, Y, X = v.shape
    Yb, Xb = Y // factor, X // factor
    return v[:, :Yb * factor, :Xb * factor].reshape(n_z, Yb, factor, Xb, factor).sum(axis=(2, 4))


def match_grid(volume: np.ndarray, reference: np.ndarray, factor: int,
               max_shift: int = 8) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """Bin ``volume`` by ``factor`` and register it to ``reference`` by an integer lateral shift.

    The shift maximizes the correlation of the two z-MIPs over their overlap, within
    ``±max_shift`` reference voxels. Returns the overlapping parts ``(a, b)`` of the binned volume
    and the reference, and the shift ``(dy, dx)`` such that ``a[:, y, x]`` is binned voxel
    ``(y + dy, x + dx)`` against reference voxel ``(y, x)`` (both offset by the overlap's start).
    """
    a = bin_lateral(volume, factor)
    b = np.asarray(reference, dtype=np.float64)
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"the volumes have {a.shape[0]} and {b.shape[0]} planes")

    def overlap(dy: int, dx: int) -> tuple[np.ndarray, np.ndarray]:
        ya, yb = max(dy, 0), max(-dy, 0)
        xa, xb = max(dx, 0), max(-dx, 0)
        h = min(a.shape[1] - ya, b.shape[1] - yb)
        w = min(a.shape[2] - xa, b.shape[2] - xb)
        return a[:, ya:ya + h, xa:xa + w], b[:, yb:yb + h, xb:xb + w]

    best, best_shift = -np.inf, (0, 0)
    for dy in range(-max_shift, max_shift + 1):
        for dx in range(-max_shift, max_shift + 1):
            pa, pb = overlap(dy, dx)
            if min(pa.shape[1:]) < 4:
                continue
            c = plane_correlations(pa.max(axis=0)[None], pb.max(axis=0)[None])[0]
            if c > best:
                best, best_shift = c, (dy, dx)
    pa, pb = overlap(*best_shift)
    return pa, pb, best_shift
