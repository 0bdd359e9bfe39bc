"""The size of a simulated PSF, estimated before simulating: a huge PSF is refused at once, in one line."""
from __future__ import annotations

import math
import time

import pytest

import lfdeconv.core.resources as resources
from lfdeconv.core.errors import UserError
from lfdeconv.simulate import estimate_psf_size, load_optics, simulate_psf
from lfdeconv.simulate.sampling import predicted_support_radius_um


def test_the_estimate_is_the_product_of_classes_kernel_and_depths():
    optics = load_optics("small")
    depths = [-4.0, 0.0, 4.0]
    est = estimate_psf_size(optics, depths)
    n_y, n_x = optics.period
    half = math.ceil(max(predicted_support_radius_um(optics, z) for z in depths) / optics.pixel_size_um[0])
    assert est.shape == (3, n_y, n_x, 2 * half + 1, 2 * half + 1)
    assert est.nbytes == 3 * n_y * n_x * (2 * half + 1) ** 2 * 4
    assert est.peak_bytes == 2 * est.nbytes
    assert estimate_psf_size(optics, depths, itemsize=8).nbytes == 2 * est.nbytes
    # a fixed kernel and a coarser voxel grid are what the simulation would make
    assert estimate_psf_size(optics, depths, kernel_shape=(9, 11), voxels_per_lenslet=3).shape == (3, 3, 3, 9, 11)
    # the widest depth sets the kernel
    assert estimate_psf_size(optics, [40.0]).shape[3] > estimate_psf_size(optics, [0.0]).shape[3]


def test_a_psf_too_large_for_memory_is_refused_before_any_depth_is_simulated(monkeypatch):
    monkeypatch.setattr(resources, "available_memory", lambda: 1 << 30)  # 1 GiB
    calls = []
    depths = [0.01 * i for i in range(3000)]
    t0 = time.perf_counter()
    with pytest.raises(UserError) as info:
        simulate_psf("small", depths, on_depth=lambda done, total: calls.append(done))
    assert time.perf_counter() - t0 < 1.0
    text = str(info.value)
    assert "\n" not in text and not calls
    est = estimate_psf_size(load_optics("small"), depths)
    assert "3000 depths" in text and "1.00 GiB" in text and "fewer depths" in text
    assert resources.format_bytes(est.peak_bytes) in text


def test_a_psf_that_fits_is_simulated_with_progress_per_depth(monkeypatch):
    monkeypatch.setattr(resources, "available_memory", lambda: 1 << 40)
    calls = []
    psf = simulate_psf("small", [0.0, 2.0], kernel_shape=(9, 9), on_depth=lambda done, total: calls.append((done, total)))
    assert calls == [(1, 2), (2, 2)] and tuple(psf.H.shape[-2:]) == (9, 9)
