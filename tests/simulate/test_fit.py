"""fit_psf recovers perturbed optical parameters from a PSF simulated with known ones."""
from __future__ import annotations

import pytest
import torch

from lfdeconv.simulate.fit import fit_psf
from lfdeconv.simulate import load_optics, simulate_psf


def test_fit_recovers_defocus_offset_and_na():
    truth = load_optics("small").replace(defocus_offset_um=1.2, na=0.47)
    depths = [-4.0, 3.0]
    measured = simulate_psf(truth, depths, kernel_shape=(21, 21), oversampling=2)
    start = truth.replace(defocus_offset_um=0.0, na=0.5)
    result = fit_psf(measured, start, fit=("defocus_offset_um", "na"), steps=3, oversampling=2)
    assert result.values["defocus_offset_um"] == pytest.approx(1.2, abs=0.02)
    assert result.values["na"] == pytest.approx(0.47, abs=2e-3)
    assert result.loss < 1e-8
    assert result.optics.na == pytest.approx(result.values["na"])
    # The starting point was measurably wrong.
    first = simulate_psf(start, depths, kernel_shape=(21, 21), oversampling=2).H
    assert float(((first - measured.H) ** 2).sum() / (measured.H ** 2).sum()) > 1e-3


def test_fit_rejects_unknown_parameter_and_wrong_period():
    optics = load_optics("small")
    measured = torch.zeros(1, 7, 7, 5, 5, dtype=torch.float64)
    with pytest.raises(ValueError, match="fit"):
        fit_psf(measured, optics, [0.0], fit=("colour",))
    with pytest.raises(ValueError, match="period"):
        fit_psf(torch.zeros(1, 5, 5, 5, 5), optics, [0.0])


def test_fit_keeps_one_sampling_for_every_evaluation(monkeypatch):
    """With oversampling=None the fit pins the start's default sampling: the loss has no jumps."""
    import lfdeconv.simulate.fit as calibrate
    from lfdeconv.simulate import required_oversampling

    optics = load_optics("small")
    measured = simulate_psf(optics.replace(na=0.47), [2.0], kernel_shape=(11, 11))
    seen = []
    real = calibrate.simulate_psf

    def spy(*args, **kwargs):
        seen.append(kwargs.get("oversampling"))
        return real(*args, **kwargs)

    monkeypatch.setattr(calibrate, "simulate_psf", spy)
    calibrate.fit_psf(measured, optics, fit=("na",), steps=1, max_evaluations=4)
    assert len(seen) >= 2 and set(seen) == {required_oversampling(optics)}
