"""Quality of a reconstructed volume against ground truth (scikit-image metrics)."""
from __future__ import annotations

from typing import Mapping

import numpy as np

__all__ = ["volume_metrics", "metrics_summary"]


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
