"""Richardson–Lucy: monotone likelihood, and numerics at the extremes."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lfdeconv import LightFieldProjector
from lfdeconv.reconstruct import (
    MEAN_FLUX_FLOOR,
    GradientReconstruction,
    RichardsonLucy,
    ZeroSensitivityWarning,
    mean_flux,
    poisson_nll,
)
from lfdeconv.reconstruct.richardson_lucy import biggs_andrews_alpha, relative_change

from tests.conftest import random_psf


def problem(gen, dtype=torch.float64, shape=(2, 3, 3, 9, 9), image=(12, 12), photons=100.0, background=None):
    H = random_psf(shape, gen, dtype)
    P = LightFieldProjector(H, background=background)
    truth = torch.rand((shape[0], *image), generator=gen, dtype=dtype)
    f = torch.poisson(P(truth).double() * photons, generator=gen).to(dtype)
    return P, truth * photons, f


def test_plain_rl_likelihood_never_increases_over_500_iterations(gen):
    P, _, f = problem(gen)
    hist = RichardsonLucy(P, max_iter=500).reconstruct(f).history
    nll = np.array(hist.nll + [hist.final_nll])
    assert len(nll) == 501
    increases = np.diff(nll)
    assert increases.max() <= 1e-12 * abs(nll[0]), increases.max()
    assert nll[-1] < nll[0]


def test_update_matches_the_formula(gen):
    """One iteration is g · Hᵀ(f / (H g + b)) / Hᵀ1 from the mean-flux start."""
    P, _, f = problem(gen, background=0.7)
    g1 = RichardsonLucy(P, max_iter=1)(f)
    sens = P.back_project(torch.ones_like(f))
    c = (f.sum() - 0.7 * f.numel()) / sens.sum()
    g0 = torch.full_like(sens, float(c))
    expected = g0 * P.back_project(f / P(g0)) / sens
    assert torch.allclose(g1, expected, rtol=1e-12, atol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("accelerate", [False, True])
def test_no_nan_or_inf_after_1000_iterations(dtype, accelerate, gen):
    P, _, f = problem(gen, dtype=dtype, shape=(2, 3, 3, 7, 7), image=(9, 9), photons=20.0)
    vol = RichardsonLucy(P, max_iter=1000, accelerate=accelerate)(f)
    assert bool(torch.isfinite(vol).all()) and bool((vol >= 0).all())
    # dark voxels decay geometrically; they must be set to 0 before they turn subnormal (slow)
    assert not bool(((vol > 0) & (vol < torch.finfo(dtype).tiny)).any())
    assert vol.dtype == dtype


def test_all_zero_image_gives_zero_volume(gen):
    P, _, f = problem(gen)
    rl = RichardsonLucy(P, max_iter=20)
    vol = rl(torch.zeros_like(f))
    assert bool((vol == 0).all())
    assert np.isfinite(rl.history.nll).all()


def test_single_hot_pixel(gen):
    P, _, f = problem(gen)
    hot = torch.zeros_like(f)
    hot[5, 7] = 1000.0
    rl = RichardsonLucy(P, max_iter=200)
    vol = rl(hot)
    assert bool(torch.isfinite(vol).all()) and bool((vol >= 0).all()) and float(vol.sum()) > 0
    model = P(vol)
    assert float(model[5, 7]) > float(model.mean())  # the light is put back near the hot pixel
    assert float(model.sum()) == pytest.approx(1000.0, rel=1e-12)  # RL conserves the flux
    assert np.all(np.diff(rl.history.nll) <= 1e-12 * abs(rl.history.nll[0]))


@pytest.mark.parametrize("scale", [1e-30, 1e30, 2.0**-100, 2.0**100])
def test_extreme_intensity_scales_give_the_same_reconstruction(scale, gen):
    P, _, f = problem(gen, dtype=torch.float32)
    rl = RichardsonLucy(P, max_iter=50)
    ref = rl(f)
    scaled = rl(f * scale)
    assert bool(torch.isfinite(scaled).all())
    if np.log2(scale) % 1 == 0:  # exact scaling of the data: the same volume bit for bit
        assert torch.equal(scaled / scale, ref)
    else:  # f · 1e±30 is rounded in float32 (6e-8), which 50 iterations amplify to 1.8e-6
        assert torch.allclose(scaled.double() / scale, ref.double(), rtol=1e-5, atol=0)


def test_saturated_uint16_counts_are_fitted_as_recorded(gen):
    """Counts above 65535 clip in a uint16 frame. RL does not know: it fits the clipped values,
    conserves the recorded flux, and the clipped light is lost, not restored."""
    P, truth, _ = problem(gen, dtype=torch.float32)
    truth = truth.clone()
    truth[1, 5:7, 5:7] *= 30  # a bright object
    clean = P(truth).double()
    counts = torch.poisson(clean * (1.5 * 65535 / float(clean.max())), generator=gen)
    saturated = counts > 65535
    data = counts.clamp(max=65535).numpy().astype(np.uint16)
    assert 0 < int(saturated.sum()) < saturated.numel() // 2  # some pixels really clip
    rl = RichardsonLucy(P, max_iter=100)
    vol = rl(data)
    assert bool(torch.isfinite(vol).all()) and bool((vol >= 0).all())
    assert rl.history.input_dtype == "uint16" and rl.history.compute_dtype == "float32"
    recorded = torch.from_numpy(data.astype(np.float64))
    model = P(vol).double()
    # the flux of the recorded data is conserved (float32 arithmetic), so the clipped counts are missing
    assert float(model.sum()) == pytest.approx(float(recorded.sum()), rel=1e-7)
    clipped = float((counts - recorded)[saturated].sum())
    assert float(counts.sum() - model.sum()) == pytest.approx(clipped, rel=1e-6)
    # at the saturated pixels the model stays near the clipped level: about 10 % of the clipped light
    # comes back (measured 0.0997), the rest is lost
    assert 0 < float((model - recorded)[saturated].sum()) < 0.25 * clipped


def test_denormal_psf_values_neither_nan_nor_change_the_result(gen):
    H = random_psf((2, 3, 3, 9, 9), gen, torch.float32)
    H[:, :, :, :2, :] = 1e-42  # subnormal in float32 (smallest normal is 1.2e-38)
    assert 0 < float(H[0, 0, 0, 0, 0]) < torch.finfo(torch.float32).tiny
    clean = H.clone()
    clean[:, :, :, :2, :] = 0
    truth = torch.rand((2, 12, 12), generator=gen)
    f = torch.poisson(LightFieldProjector(clean)(truth) * 50, generator=gen)
    P = LightFieldProjector(H)
    # the slow operands never reach the GEMMs (scripts/bench_denormals.py times the difference)
    assert P.flushed_subnormals > 0
    tiny = torch.finfo(torch.float32).tiny
    for w in (P.weight_forward, P.weight_back):
        assert not bool(((w != 0) & (w.abs() < tiny)).any())
    vol = RichardsonLucy(P, max_iter=100)(f)
    ref = RichardsonLucy(LightFieldProjector(clean), max_iter=100)(f)
    assert bool(torch.isfinite(vol).all())
    assert torch.equal(vol, ref)


def test_float32_conversion_flushes_new_subnormals(gen):
    H = random_psf((1, 3, 3, 5, 5), gen)
    H[0, 0, 0, 0, 0] = 1e-40  # normal in float64, subnormal in float32
    P = LightFieldProjector(H)
    assert P.flushed_subnormals == 0
    P = P.to(torch.float32)
    assert P.flushed_subnormals > 0


def test_voxels_no_pixel_sees_are_zero_with_a_warning(gen):
    H = random_psf((2, 3, 3, 5, 5), gen)
    H[1, 1, 2] = 0.0  # depth 1, class (1, 2): dark
    P = LightFieldProjector(H)
    f = torch.poisson(P(torch.rand((2, 9, 9), generator=gen, dtype=torch.float64)) * 100, generator=gen)
    rl = RichardsonLucy(P, max_iter=30)
    with pytest.warns(ZeroSensitivityWarning, match="9 voxel"):
        vol = rl(f)
    assert rl.history.zero_sensitivity_voxels == 9
    assert bool((vol[1, 1::3, 2::3] == 0).all())
    assert bool(torch.isfinite(vol).all())


def test_bad_data_errors(gen):
    P, _, f = problem(gen)
    rl = RichardsonLucy(P, max_iter=3)
    bad = f.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN or Inf"):
        rl(bad)
    bad[0, 0] = float("inf")
    with pytest.raises(ValueError, match="NaN or Inf"):
        rl(bad)
    bad[0, 0] = -3.0
    with pytest.raises(ValueError, match="negative value.*do not subtract the background"):
        rl(bad)
    clamped = RichardsonLucy(P, max_iter=3, clamp_negative=True)
    vol = clamped(bad)
    assert clamped.history.clamped_pixels == 1 and bool(torch.isfinite(vol).all())
    with pytest.raises(ValueError, match=r"image must be \(Y, X\) or a batch"):
        rl(f[None, None])
    with pytest.raises(ValueError, match="init has shape"):
        rl(f, init=torch.ones((1, 12, 12), dtype=torch.float64))
    with pytest.raises(TypeError, match="must be a LightFieldProjector"):
        RichardsonLucy(lambda v: v)
    P_bg = LightFieldProjector(P.H, background=torch.ones((12, 12), dtype=torch.float64))
    with pytest.raises(ValueError, match=r"background image has shape \(12, 12\) but the image is \(9, 10\)"):
        RichardsonLucy(P_bg, max_iter=2)(torch.ones((9, 10), dtype=torch.float64))


def test_batched_equals_unbatched(gen):
    P, truth, f = problem(gen)
    f2 = torch.poisson(P(truth.flip(-1)).double(), generator=gen)
    batch = torch.stack([f, f2])
    vols = RichardsonLucy(P, max_iter=40)(batch)
    assert vols.shape == (2, 2, 12, 12)
    for b, img in enumerate((f, f2)):
        assert torch.allclose(vols[b], RichardsonLucy(P, max_iter=40)(img), rtol=1e-13, atol=0)


@pytest.mark.parametrize("low", [torch.float16, torch.bfloat16])
def test_half_precision_input_is_computed_in_float32(low, gen):
    P, _, f = problem(gen, dtype=torch.float32)
    rl = RichardsonLucy(P, max_iter=10)
    vol = rl(f.to(low))
    assert vol.dtype == torch.float32
    assert rl.history.input_dtype == str(low).replace("torch.", "") and rl.history.compute_dtype == "float32"
    assert torch.allclose(vol, rl(f.to(low).float()), rtol=0, atol=0)


def test_stopping_rules_and_callback(gen):
    P, _, f = problem(gen)
    calls = []
    rl = RichardsonLucy(P, max_iter=1000, rel_tol=1e-3)
    vol = rl(f, callback=lambda k, v, s: calls.append((k, v.shape, s["nll"])))
    h = rl.history
    assert h.stop_reason == "rel_tol" and h.iterations < 1000 and h.rel_change[-1] < 1e-3
    assert [c[0] for c in calls] == list(range(h.iterations)) and calls[0][1] == vol.shape
    assert [c[2] for c in calls] == h.nll
    rl = RichardsonLucy(P, max_iter=1000, time_limit_s=0.0)
    rl(f)
    assert rl.history.stop_reason == "time_limit" and rl.history.iterations == 1
    rl = RichardsonLucy(P, max_iter=1000)
    rl(f, callback=lambda k, v, s: k == 4)
    assert rl.history.stop_reason == "callback" and rl.history.iterations == 5


def test_acceleration_reaches_a_lower_likelihood_sooner(gen):
    P, _, f = problem(gen, photons=1000.0)
    plain = RichardsonLucy(P, max_iter=40).reconstruct(f).history
    fast = RichardsonLucy(P, max_iter=40, accelerate=True).reconstruct(f).history
    assert fast.final_nll < plain.final_nll
    assert max(fast.alpha) > 0 and all(0 <= a <= 1 for a in fast.alpha)


def test_background_is_modelled_not_subtracted(gen):
    P, truth, f = problem(gen, background=5.0)
    f_before = f.clone()
    rl = RichardsonLucy(P, max_iter=100)
    vol = rl(f)
    assert torch.equal(f, f_before)
    # the model with background explains the data better than the start
    assert float(poisson_nll(P(vol), f)) < rl.history.nll[0]
    assert float(P(vol).sum()) == pytest.approx(float(f.sum()), rel=1e-6)


def test_sensitivity_follows_a_new_psf(gen):
    """Hᵀ1 is cached per image shape; loading another PSF into the projector must not reuse it."""
    P, _, f = problem(gen)
    H2 = 3.0 * random_psf(tuple(P.H.shape), gen)
    rl = RichardsonLucy(P, max_iter=5)
    rl(f)
    rl.projector.load_state_dict({"H": H2})
    assert torch.equal(rl.sensitivity(tuple(f.shape)), LightFieldProjector(H2).sensitivity(tuple(f.shape)))
    assert torch.allclose(rl(f), RichardsonLucy(LightFieldProjector(H2), max_iter=5)(f), rtol=1e-12, atol=0)
    cached = rl.sensitivity(tuple(f.shape))
    assert rl.sensitivity(tuple(f.shape)) is cached  # unchanged projector: the cache is used


def test_custom_start_volume(gen):
    P, truth, f = problem(gen)
    rl = RichardsonLucy(P, max_iter=0)
    assert torch.equal(rl(f, init=truth), truth)


def test_psf_that_requires_grad_is_flagged(gen):
    H = random_psf((1, 3, 3, 5, 5), gen).requires_grad_(True)
    with pytest.warns(UserWarning, match="detached PSF"):
        RichardsonLucy(LightFieldProjector(H), max_iter=1)


def test_decaying_voxels_are_set_to_zero_before_they_turn_subnormal(gen):
    """Data below the background: every voxel halves each iteration and would pass through the
    subnormal range (about iterations 115–140 in float32), where CPU arithmetic is ~20× slower."""
    H = random_psf((1, 3, 3, 5, 5), gen, torch.float32)
    P = LightFieldProjector(H, background=2.0)
    f = torch.ones((9, 9))
    tiny = torch.finfo(torch.float32).tiny
    seen_subnormal = []
    RichardsonLucy(P, max_iter=160)(f, callback=lambda k, v, s: seen_subnormal.append(bool(((v > 0) & (v < tiny)).any())))
    assert not any(seen_subnormal)


def test_an_all_zero_image_in_a_batch_keeps_rel_tol_working(gen):
    """An all-zero estimate does not change: its relative change is 0, not 0 · inf = NaN."""
    P, _, f = problem(gen)
    alone = RichardsonLucy(P, max_iter=1000, rel_tol=1e-3)
    vol_alone = alone(f)
    assert alone.history.stop_reason == "rel_tol"
    rl = RichardsonLucy(P, max_iter=1000, rel_tol=1e-3)
    vols = rl(torch.stack([f, torch.zeros_like(f)]))
    assert np.isfinite(rl.history.rel_change).all()
    assert rl.history.stop_reason == "rel_tol" and rl.history.iterations == alone.history.iterations
    assert bool((vols[1] == 0).all())
    assert torch.allclose(vols[0], vol_alone, rtol=1e-13, atol=0)
    zero = RichardsonLucy(P, max_iter=50, rel_tol=1e-3)
    zero(torch.zeros_like(f))
    assert zero.history.rel_change == [0.0] and zero.history.stop_reason == "rel_tol"


def test_relative_change_from_zero():
    zero, one = torch.zeros((1, 2, 3)), torch.ones((1, 2, 3))
    assert relative_change(zero, zero).tolist() == [0.0]
    assert relative_change(one, zero).tolist() == [math.inf]
    assert relative_change(2 * one, one).tolist() == [1.0]


@pytest.mark.parametrize("fraction", [0.5, 1.5])
def test_rl_and_the_gradient_method_start_from_the_same_mean_flux(fraction, gen):
    """One mean-flux start, also where the background explains more than the data (fraction 1.5)."""
    _, _, f = problem(gen)
    background = fraction * float(f.mean())
    P = LightFieldProjector(random_psf((2, 3, 3, 9, 9), gen), background=background)
    start = RichardsonLucy(P, max_iter=0)(f)
    s = mean_flux(P, f)
    assert torch.allclose(start, torch.full_like(start, float(s)), rtol=1e-14, atol=0)
    assert torch.allclose(GradientReconstruction(P, f).volume().detach(), start, rtol=1e-14, atol=0)
    above = float(f.sum()) - background * f.numel()
    expected = max(above, MEAN_FLUX_FLOOR * float(f.sum())) / float(P.sensitivity(tuple(f.shape)).sum())
    assert float(s) == pytest.approx(expected, rel=1e-12)
    assert (above < 0) == (fraction > 1)  # the second case is floored


def test_denominator_guard_where_the_model_is_zero_but_counts_were_recorded(gen):
    """Pixels no voxel reaches (μ = H g = 0) that hold counts: f / μ is inf there and the plain
    update gives 0 · inf = NaN; the guard max(μ, eps · max f) keeps the update finite, and such
    pixels, which the model cannot explain, leave the reconstruction unchanged."""
    n_z, n, k = 2, 3, 5
    H = random_psf((n_z, n, n, k, k), gen)
    for a in range(n):
        for t in range(k):
            for b in range(n):
                for s in range(k):
                    if (a + t - k // 2) % n == 0 and (b + s - k // 2) % n == 0:
                        H[:, a, b, t, s] = 0.0  # no light reaches the pixels (0 mod 3, 0 mod 3)
    P = LightFieldProjector(H)
    unseen = torch.zeros((12, 12), dtype=torch.bool)
    unseen[::3, ::3] = True
    g0 = torch.rand((n_z, 12, 12), generator=gen, dtype=torch.float64) + 0.5
    assert bool((P(g0)[unseen] == 0).all()) and bool((P(g0)[~unseen] > 0).all())
    f = torch.poisson(P(g0) * 100, generator=gen)
    f[unseen] = 7.0  # counts where the model is 0 (hot or stray-light pixels)
    assert bool(torch.isnan(P.back_project(f / P(g0))).any())  # the unguarded ratio
    rl = RichardsonLucy(P, max_iter=20)
    vol = rl(f, init=g0)
    assert bool(torch.isfinite(vol).all()) and bool((vol >= 0).all())
    without = f.clone()
    without[unseen] = 0.0
    assert torch.equal(vol, RichardsonLucy(P, max_iter=20)(without, init=g0))
    assert math.isinf(rl.history.final_nll)  # no volume explains counts where μ = 0


def _biggs_andrews_reference(A, b, f, x0, iterations):
    """Accelerated RL as Biggs & Andrews (Appl. Opt. 36:1766, 1997) write it, on a dense matrix A
    (pixels × voxels), in float64 numpy:

        y_k = x_k + α_k h_k,  h_k = x_k − x_{k−1}           (prediction, kept ≥ 0 for RL)
        x_{k+1} = y_k + g_k,  g_k = ψ(y_k) − y_k            (ψ: one RL iteration)
        α_k = Σ g_{k−1} g_{k−2} / Σ g_{k−2} g_{k−2},  0 ≤ α_k ≤ 1  (0 until two g are known)
    """
    sens = A.T @ np.ones(A.shape[0])

    def psi(y):
        return y * (A.T @ (f / (A @ y + b))) / sens

    x, x_prev, g, iterates, alphas = x0, None, [], [], []
    for _ in range(iterations):
        alpha = 0.0
        if len(g) >= 2:
            alpha = float(np.clip(g[-1] @ g[-2] / (g[-2] @ g[-2]), 0.0, 1.0))
        y = x if x_prev is None else np.maximum(x + alpha * (x - x_prev), 0.0)
        x_new = y + (psi(y) - y)
        g.append(psi(y) - y)
        x_prev, x = x, x_new
        iterates.append(x)
        alphas.append(alpha)
    return iterates, alphas


def test_biggs_andrews_acceleration_matches_the_paper(gen):
    P, _, f = problem(gen, shape=(2, 3, 3, 5, 5), image=(9, 9), photons=200.0, background=0.5)
    n_z, (Y, X) = P.n_z, f.shape
    columns = P.forward_project(torch.eye(n_z * Y * X, dtype=torch.float64).view(-1, n_z, Y, X))  # H e_j
    A = columns.reshape(n_z * Y * X, Y * X).T.numpy()
    f_np = f.flatten().numpy()
    x0 = np.full(n_z * Y * X, (f_np.sum() - 0.5 * f_np.size) / A.sum())  # the mean-flux start
    reference, ref_alpha = _biggs_andrews_reference(A, 0.5, f_np, x0, 40)
    iterates = []
    rl = RichardsonLucy(P, max_iter=40, accelerate=True)
    rl(f, callback=lambda k, v, s: iterates.append(v.flatten().numpy().copy()))
    assert max(ref_alpha) > 0.5  # the extrapolation is really used
    assert len(iterates) == 40
    assert np.allclose(rl.history.alpha, ref_alpha, rtol=1e-11, atol=0)  # measured 6e-14
    for ours, theirs in zip(iterates, reference):
        assert np.allclose(ours, theirs, rtol=1e-11, atol=0)  # measured 1e-13


def test_biggs_andrews_alpha_is_clamped_to_0_1():
    step_before = torch.tensor([[1.0, 2.0, 0.0]]).view(1, 3, 1, 1)
    for step, expected in (([0.5, 1.0, 7.0], 0.5), ([-1.0, 0.0, 0.0], 0.0), ([3.0, 6.0, 0.0], 1.0)):
        alpha = biggs_andrews_alpha(torch.tensor([step]).view(1, 3, 1, 1), step_before)
        assert alpha.shape == (1, 1, 1, 1) and alpha.dtype == torch.float64 and float(alpha) == expected
    assert float(biggs_andrews_alpha(step_before, torch.zeros_like(step_before))) == 0.0


@pytest.mark.parametrize("shape", [(1, 1), (5, 7), (2, 4, 6), (1, 1, 8)])
@pytest.mark.parametrize("compute", [torch.float32, torch.float64])
@pytest.mark.parametrize("given", [torch.float16, torch.bfloat16, torch.uint8, torch.int64, torch.float32, torch.float64])
def test_dtypes_on_several_shapes(shape, compute, given, gen):
    """Any real input dtype is computed in the projector's dtype; the result equals that of the converted data."""
    P = LightFieldProjector(random_psf((2, 3, 3, 3, 3), gen, compute))
    data = torch.randint(0, 50, shape, generator=gen).to(given)
    rl = RichardsonLucy(P, max_iter=3)
    vol = rl(data)
    assert vol.dtype == compute and vol.shape == (*shape[:-2], 2, *shape[-2:])
    assert rl.history.input_dtype == str(given).replace("torch.", "")
    assert rl.history.compute_dtype == str(compute).replace("torch.", "")
    assert torch.equal(vol, RichardsonLucy(P, max_iter=3)(data.to(compute)))
