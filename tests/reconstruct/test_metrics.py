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


# ---- truth agreement and artifact metrics -------------------------------------------------------
from lfdeconv.reconstruct.metrics import (  # noqa: E402
    harmonic_share,
    native_plane_ratio,
    pearson,
    plane_nrmse,
    truth_agreement,
)


def test_pearson_against_its_definition_and_extremes(rng):
    a, b = rng.random((3, 5, 6)), rng.random((3, 5, 6))
    assert pearson(a, b) == pytest.approx(np.corrcoef(a.ravel(), b.ravel())[0, 1], rel=1e-12)
    assert pearson(a, 3 * a + 2) == pytest.approx(1.0)
    assert pearson(a, -a) == pytest.approx(-1.0)
    assert np.isnan(pearson(a, np.ones_like(a)))
    with pytest.raises(ValueError):
        pearson(a, b[:2])


def test_nrmse_fits_one_scale_and_is_per_plane(rng):
    t = rng.random((4, 6, 6))
    overall, planes = plane_nrmse(t, 7.5 * t)          # units differ only: perfect after the fit
    assert overall == pytest.approx(0.0, abs=1e-12) and np.allclose(planes, 0.0, atol=1e-12)
    e = t + 0.1 * rng.standard_normal(t.shape)
    overall, planes = plane_nrmse(t, e, fit_scale=False)
    assert overall == pytest.approx(np.linalg.norm(e - t) / np.linalg.norm(t), rel=1e-12)
    np.testing.assert_allclose(planes, [np.linalg.norm(e[k] - t[k]) / np.linalg.norm(t[k]) for k in range(4)])
    assert plane_nrmse(t, np.zeros_like(t))[0] == pytest.approx(1.0)
    t[2] = 0
    assert np.isnan(plane_nrmse(t, e)[1][2])
    m = truth_agreement(t, e)
    assert set(m) == {"pearson", "pearson_planes", "nrmse", "nrmse_planes"} and len(m["pearson_planes"]) == 4


def test_native_plane_ratio_against_its_definition():
    v = np.ones((5, 4, 4))
    v[2] *= 5.0
    v[1] *= 2.0
    assert native_plane_ratio(v, 2) == pytest.approx(5.0 / 1.5)
    assert native_plane_ratio(v, 0) == pytest.approx(1.0 / 2.0)        # one neighbour at the edge
    assert native_plane_ratio(v, -1) == pytest.approx(1.0)
    assert native_plane_ratio(np.ones((3, 2, 2)), 1) == 1.0
    dark = np.zeros((3, 2, 2))
    dark[1] = 1
    assert native_plane_ratio(dark, 1) == np.inf
    with pytest.raises(ValueError, match="outside"):
        native_plane_ratio(v, 5)
    with pytest.raises(ValueError, match="2 planes"):
        native_plane_ratio(v[:1], 0)


@pytest.mark.parametrize("period", [8, 3, 5])
def test_harmonic_share_of_a_lenslet_comb_is_one_and_of_a_smooth_plane_is_zero(period):
    n = 12 * period
    y, x = np.mgrid[:n, :n]
    comb = ((y % period == 1) & (x % period == period // 2)).astype(float)
    assert harmonic_share(comb, period) > 0.999
    smooth = np.exp(-((y - 0.4 * n) ** 2 + (x - 0.55 * n) ** 2) / (2 * (n / 8) ** 2))
    assert harmonic_share(smooth, period) < 1e-4
    # a comb riding on the smooth plane: the share is the comb's part of the (DC-free) power
    mixed = harmonic_share(smooth + comb, period)
    assert 0.01 < mixed < 0.99
    assert harmonic_share(np.full((n, n), 3.0), period) == 0.0


def test_harmonic_share_band_against_its_definition(rng):
    """Unwindowed, a pure cosine at a harmonic frequency is all in the band; one half-way between two
    harmonics is not; white noise puts in the band the share of frequencies the band covers."""
    n, p = 96, 8
    y, x = np.mgrid[:n, :n]
    assert harmonic_share(np.cos(2 * np.pi * 2 * x / p), p, window=False) == pytest.approx(1.0)
    assert harmonic_share(np.cos(2 * np.pi * 1 * y / p), p, window=False) == pytest.approx(1.0)
    assert harmonic_share(np.cos(2 * np.pi * 1.5 * x / p), p, window=False) == pytest.approx(0.0, abs=1e-20)
    f = np.fft.fftfreq(n)
    r = max(0.1 / p, 1.5 / n)
    near = np.abs((f[:, None] * p - np.round(f[:, None] * p)) / p) <= r + 1e-12
    near_dc = np.abs(f) <= r + 1e-12
    band = (near & near.T) & ~(near_dc[:, None] & near_dc[None, :])
    expected = band.sum() / (n * n - 1)
    shares = [harmonic_share(rng.standard_normal((n, n)), p, window=False) for _ in range(20)]
    assert np.mean(shares) == pytest.approx(expected, rel=0.05)
    with pytest.raises(ValueError, match="period"):
        harmonic_share(np.ones((8, 8)), 1.0)
    with pytest.raises(ValueError, match="plane"):
        harmonic_share(np.ones(8), 4)


def test_native_plane_ratio_of_two_straddling_planes_and_native_planes():
    from lfdeconv.reconstruct.metrics import native_planes

    v = np.ones((6, 3, 3))
    v[2:4] *= 4.0
    v[1] *= 2.0
    assert native_plane_ratio(v, [2, 3]) == pytest.approx(4.0 / 1.5)
    with pytest.raises(ValueError, match="adjacent"):
        native_plane_ratio(v, [1, 3])
    with pytest.raises(ValueError, match="no neighbour"):
        native_plane_ratio(v[:2], [0, 1])
    assert native_planes([-1.0, 0.0, 1.0]) == [1]
    assert native_planes([1.5, 0.5, -0.5, -1.5]) == [1, 2]
    assert native_planes([1.0, 2.0]) == []
