"""Quality of a reconstructed volume against ground truth (scikit-image metrics)."""
from __future__ import annotations

import numpy as np


def volume_metrics(truth: np.ndarray, estimate: np.ndarray) -> dict[str, float]:
    """PSNR (dB, data range of the truth), SSIM (mean over depth planes) and NRMSE of ``(n_z, Y, X)`` volumes.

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
