"""Volume metrics: NRMSE and PSNR as defined, and a summary line that says what they measure."""
from __future__ import annotations

import numpy as np
import pytest

from lfdeconv.reconstruct.metrics import metrics_summary, volume_metrics


def test_nrmse_and_psnr_follow_their_definitions(rng):
    truth = rng.random((3, 9, 9)) * 50
    estimate = truth * 1.1
    m = volume_metrics(truth, estimate)
    assert m["nrmse"] == pytest.approx(0.1, rel=1e-12)  # ‖0.1 truth‖ / ‖truth‖
    mse = np.mean((0.1 * truth) ** 2)
    assert m["psnr_db"] == pytest.approx(10 * np.log10((truth.max() - truth.min()) ** 2 / mse), rel=1e-12)
    assert volume_metrics(truth, np.zeros_like(truth))["nrmse"] == pytest.approx(1.0)


def test_summary_explains_nrmse_beside_psnr():
    line = metrics_summary({"psnr_db": 27.123, "ssim": 0.81234, "nrmse": 0.4321})
    assert line.startswith("PSNR 27.12 dB (error against the truth's peak; higher is better), SSIM 0.812, NRMSE 0.432")
    assert "‖reconstruction − truth‖ / ‖truth‖" in line and "0 is perfect" in line
