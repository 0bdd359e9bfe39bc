"""Gradient-based reconstruction: analytic gradients, optimizers, nonnegativity, regularizers, stability, dtypes."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from lfdeconv import LightFieldProjector
from lfdeconv.reconstruct.gradient import (
    NONNEGATIVITY,
    GradientReconstruction,
    NonFiniteError,
    latent_from_volume,
    make_optimizer,
    mean_flux,
    reconstruct_gradient,
    volume_from_latent,
)
from lfdeconv.reconstruct.regularizers import RegularizerConfig, l1_norm, regularization_terms, total_variation

from tests.conftest import random_psf

F64 = torch.float64


def smooth_volume(shape, gen, dtype=F64, level=1.0):
    """A smooth positive volume ``(n_z, Y, X)`` (random low frequencies around ``level``)."""
    n_z, Y, X = shape
    coarse = torch.rand((n_z, 1, (Y + 3) // 4, (X + 3) // 4), generator=gen, dtype=dtype)
    up = torch.nn.functional.interpolate(coarse, size=(Y, X), mode="bilinear", align_corners=True)[:, 0]
    return level * (0.2 + up)


@pytest.fixture
def problem(gen):
    """A small float64 problem with a scalar background and Poisson data."""
    H = random_psf((2, 3, 3, 7, 7), gen)
    P = LightFieldProjector(H, background=0.5)
    truth = smooth_volume((2, 10, 11), gen, level=3.0)
    f = torch.poisson(P(truth), generator=gen)
    return P, truth, f


# -- gradients -----------------------------------------------------------------------------------


@pytest.mark.parametrize("nonnegativity", ["clamp", "softplus", "exp", "square"])
def test_poisson_gradient_equals_analytic_backprojection(problem, gen, nonnegativity):
    P, truth, f = problem
    g0 = smooth_volume(truth.shape, gen, level=2.0)
    model = GradientReconstruction(P, f, nonnegativity=nonnegativity, init=g0, intensity_floor=0.0)
    model.objective().total.backward()
    s = float(mean_flux(P, f))
    theta = model.latent.detach()
    dphi = {"clamp": torch.ones_like(theta), "softplus": torch.sigmoid(theta),
            "exp": torch.exp(theta), "square": 2 * theta}[nonnegativity]
    g = model.volume().detach()
    assert torch.allclose(g, g0, rtol=1e-14, atol=0)  # the start volume is represented exactly
    analytic = P.back_project(1 - f / (P.forward_project(g) + 0.5)) / f.sum() * s * dphi
    assert torch.allclose(model.latent.grad, analytic, rtol=1e-13, atol=1e-14 * float(analytic.abs().max()))


def test_least_squares_gradient_equals_analytic_backprojection(problem, gen):
    P, truth, f = problem
    g0 = smooth_volume(truth.shape, gen, level=2.0)
    model = GradientReconstruction(P, f, loss="least_squares", nonnegativity="clamp", init=g0)
    model.objective().total.backward()
    s = float(mean_flux(P, f))
    analytic = P.back_project(P(g0) - f) / (0.5 * (f**2).sum()) * s
    assert torch.allclose(model.latent.grad, analytic, rtol=1e-13, atol=1e-14 * float(analytic.abs().max()))


def test_poisson_data_term_is_zero_for_the_true_model_and_positive_otherwise(gen):
    H = random_psf((2, 3, 3, 7, 7), gen)
    P = LightFieldProjector(H, background=0.5)
    truth = smooth_volume((2, 10, 11), gen, level=3.0)
    f = P(truth)  # noiseless: the truth is a perfect model
    at_truth = GradientReconstruction(P, f, init=truth, intensity_floor=0.0).objective()
    elsewhere = GradientReconstruction(P, f, intensity_floor=0.0).objective()
    assert abs(float(at_truth.total.detach())) < 1e-12
    assert float(elsewhere.total.detach()) > 1e-3


def test_parametrizations_invert(gen):
    u = torch.rand((3, 4, 5), generator=gen, dtype=F64) * 10 + 1e-3
    for kind in NONNEGATIVITY:
        assert torch.allclose(volume_from_latent(latent_from_volume(u, kind), kind), u, rtol=1e-14, atol=0)
    with pytest.raises(ValueError, match="nonnegativity"):
        volume_from_latent(u, "relu")


def test_mean_flux_start_reproduces_the_counts_above_background(problem):
    P, truth, f = problem
    model = GradientReconstruction(P, f)
    expected = model.expected_image().detach()
    assert torch.allclose(expected.sum(), f.sum(), rtol=1e-13, atol=0)
    assert float(model.volume().detach().std()) < 1e-12  # constant


# -- optimizers ----------------------------------------------------------------------------------


@pytest.fixture
def noiseless(gen):
    """A tiny noiseless problem with one depth (well determined): PSF, truth, data."""
    H = random_psf((1, 3, 3, 7, 7), gen)
    P = LightFieldProjector(H, background=0.1)
    truth = smooth_volume((1, 12, 12), gen, level=2.0)
    return P, truth, P(truth)


@pytest.mark.parametrize("optimizer,steps,lr", [("adam", 300, 0.05), ("lbfgs", 15, 1.0)])
def test_optimizers_decrease_the_loss_and_approach_the_truth(noiseless, optimizer, steps, lr):
    P, truth, f = noiseless
    model = GradientReconstruction(P, f)
    start_error = float((model.volume().detach() - truth).norm())
    history = model.fit(steps, optimizer, lr=lr)
    error = float((model.volume().detach() - truth).norm())
    assert history.iterations == steps and len(history.data_term) == steps and len(history.lr) == steps
    assert history.final_loss < 0.01 * history.loss[0]
    assert error < 0.3 * start_error, (start_error, error)


def test_optimizer_given_as_factory_or_instance(noiseless):
    P, truth, f = noiseless
    a = GradientReconstruction(P, f)
    h_a = a.fit(20, lambda params: torch.optim.Adam(params, lr=0.05))
    b = GradientReconstruction(P, f)
    h_b = b.fit(20, torch.optim.Adam(b.parameters(), lr=0.05))
    c = GradientReconstruction(P, f)
    h_c = c.fit(20, "Adam", lr=0.05)
    assert h_a.loss == h_b.loss == h_c.loss
    with pytest.raises(ValueError, match="does not hold"):
        c.fit(1, torch.optim.Adam(a.parameters(), lr=0.05))
    with pytest.raises(ValueError, match="unknown optimizer"):
        make_optimizer("adamm", list(c.parameters()))
    with pytest.raises(ValueError, match="lr="):
        make_optimizer("sgd", list(c.parameters()))


def test_scheduler_and_callback_drive_the_loop(noiseless):
    P, truth, f = noiseless
    model = GradientReconstruction(P, f)
    seen = []

    def callback(step, loss, m):
        seen.append(step)
        return step == 9

    history = model.fit(50, "adam", lr=0.1, callback=callback,
                        scheduler=lambda opt: torch.optim.lr_scheduler.StepLR(opt, step_size=5, gamma=0.5))
    assert seen == list(range(10)) and history.iterations == 10
    assert "callback" in history.stop_reason
    assert history.lr[:6] == [0.1] * 5 + [0.05]


def test_learning_rate_transfers_across_data_scales(noiseless):
    """Scaling the data by α scales the reconstruction by α along the same optimisation path."""
    P, truth, f = noiseless
    P = LightFieldProjector(P.H, background=None)
    f = P(truth)
    small = GradientReconstruction(P, f)
    h_small = small.fit(30, "adam", lr=0.05)
    large = GradientReconstruction(P, 1000.0 * f)
    h_large = large.fit(30, "adam", lr=0.05)
    assert np.allclose(h_small.loss, h_large.loss, rtol=1e-10, atol=0)
    assert torch.allclose(1000.0 * small.volume(), large.volume(), rtol=1e-13, atol=0)


# -- nonnegativity -------------------------------------------------------------------------------


@pytest.mark.parametrize("nonnegativity", NONNEGATIVITY)
def test_every_nonnegativity_option_keeps_the_volume_nonnegative(problem, nonnegativity):
    P, truth, f = problem
    # least squares on Poisson data pulls dark voxels below 0 when unconstrained
    model = GradientReconstruction(P, f, loss="least_squares", nonnegativity=nonnegativity)
    model.fit(40, "adam", lr=0.3)
    g = model.volume().detach()
    assert bool(torch.isfinite(g).all())
    assert float(g.min()) >= 0.0
    if nonnegativity == "clamp":
        assert float(model.latent.detach().min()) >= 0.0


def test_unconstrained_least_squares_would_go_negative(problem):
    """The problem of the test above does need the constraint (so that test can fail)."""
    P, truth, f = problem
    model = GradientReconstruction(P, f, loss="least_squares", nonnegativity="clamp")
    opt = torch.optim.Adam(model.parameters(), lr=0.3)
    for _ in range(40):
        opt.zero_grad()
        # the same objective without the projection or relu: θ is the volume / s
        mu = P(model.scale[0] * model.latent)
        loss = 0.5 * ((mu - f) ** 2).sum()
        loss.backward()
        opt.step()
    assert float(model.latent.detach().min()) < 0


# -- regularizers --------------------------------------------------------------------------------


def tv_direct(g: np.ndarray, kind: str, lateral: float, axial: float, eps: float = 0.0) -> float:
    """Total variation by loops over voxels, forward differences, nothing across the edges."""
    n_z, Y, X = g.shape
    total = 0.0
    for z, y, x in itertools.product(range(n_z), range(Y), range(X)):
        dz = g[z + 1, y, x] - g[z, y, x] if z + 1 < n_z else 0.0
        dy = g[z, y + 1, x] - g[z, y, x] if y + 1 < Y else 0.0
        dx = g[z, y, x + 1] - g[z, y, x] if x + 1 < X else 0.0
        d = (axial * dz, lateral * dy, lateral * dx)
        if kind == "isotropic":
            total += np.sqrt(sum(v * v for v in d) + eps**2) - eps
        else:
            total += sum(np.sqrt(v * v + eps**2) - eps for v in d)
    return total


@pytest.mark.parametrize("kind", ["isotropic", "anisotropic"])
@pytest.mark.parametrize("lateral,axial,eps", [(1.0, 1.0, 0.0), (0.7, 0.2, 0.0), (1.0, 3.0, 0.05)])
def test_total_variation_matches_direct_definition(gen, kind, lateral, axial, eps):
    g = torch.randn((3, 4, 5), generator=gen, dtype=F64)
    ours = float(total_variation(g, kind=kind, lateral_weight=lateral, axial_weight=axial, smoothing=eps))
    assert ours == pytest.approx(tv_direct(g.numpy(), kind, lateral, axial, eps), rel=1e-12)


def test_regularizers_per_volume_and_on_constants(gen):
    batch = torch.randn((2, 3, 4, 5), generator=gen, dtype=F64)
    per = total_variation(batch, per_volume=True)
    assert per.shape == (2,)
    assert torch.allclose(per, torch.stack([total_variation(batch[0]), total_variation(batch[1])]))
    assert float(total_variation(torch.full((2, 3, 3), 4.0))) == 0.0
    assert float(l1_norm(batch)) == pytest.approx(float(np.abs(batch.numpy()).sum()), rel=1e-12)
    assert torch.allclose(l1_norm(batch, per_volume=True), batch.abs().flatten(1).sum(1))
    terms = regularization_terms(batch, RegularizerConfig(tv=2.0, l1=0.5))
    assert float(terms["tv"]) == pytest.approx(2.0 * float(total_variation(batch)))
    assert float(terms["l1"]) == pytest.approx(0.5 * float(l1_norm(batch)))
    assert regularization_terms(batch, RegularizerConfig()) == {}
    # a constant volume has a zero TV gradient (no NaN from the norm at 0)
    c = torch.full((2, 3, 3), 1.0, requires_grad=True)
    total_variation(c).backward()
    assert bool(torch.isfinite(c.grad).all()) and float(c.grad.abs().max()) == 0.0


def test_regularizer_config_validation():
    with pytest.raises(ValueError, match="tv"):
        RegularizerConfig(tv=-1.0)
    with pytest.raises(ValueError, match="tv_kind"):
        RegularizerConfig(tv_kind="hessian")


def test_weight_zero_gives_the_unregularized_result_and_weights_act(problem):
    P, truth, f = problem
    plain = GradientReconstruction(P, f)
    h_plain = plain.fit(25, "adam", lr=0.1)
    zero = GradientReconstruction(P, f, regularizer=RegularizerConfig(tv=0.0, l1=0.0, tv_axial=0.3))
    h_zero = zero.fit(25, "adam", lr=0.1)
    assert h_plain.loss == h_zero.loss
    assert torch.equal(plain.volume(), zero.volume())
    tv = GradientReconstruction(P, f, regularizer=RegularizerConfig(tv=0.05))
    tv.fit(25, "adam", lr=0.1)
    l1 = GradientReconstruction(P, f, regularizer=RegularizerConfig(l1=0.5))
    l1.fit(25, "adam", lr=0.1)
    g_plain = plain.volume().detach()
    assert float(total_variation(tv.volume().detach())) < 0.9 * float(total_variation(g_plain))
    assert float(l1_norm(l1.volume().detach())) < 0.95 * float(l1_norm(g_plain))


def test_regularization_is_normalized_by_scale_and_voxels(problem):
    P, truth, f = problem
    model = GradientReconstruction(P, f, init=truth, regularizer=RegularizerConfig(tv=0.3, l1=0.2))
    with torch.no_grad():
        obj = model.objective()
    u = truth / mean_flux(P, f)[0]
    assert float(obj.regularization["tv"][0]) == pytest.approx(0.3 * float(total_variation(u)) / u.numel(), rel=1e-12)
    assert float(obj.regularization["l1"][0]) == pytest.approx(0.2 * float(l1_norm(u)) / u.numel(), rel=1e-12)
    assert float(obj.total) == pytest.approx(float(obj.data[0] + obj.regularization["tv"][0] + obj.regularization["l1"][0]))


# -- stability -----------------------------------------------------------------------------------


def test_huge_learning_rate_stops_with_a_message_and_keeps_a_finite_volume(gen):
    H = random_psf((2, 3, 3, 7, 7), gen, dtype=torch.float32)
    P = LightFieldProjector(H, background=0.5)
    f = torch.poisson(P(smooth_volume((2, 10, 11), gen, dtype=torch.float32, level=3.0)), generator=gen)
    model = GradientReconstruction(P, f, nonnegativity="exp")
    start = model.volume().detach().clone()
    with pytest.raises(NonFiniteError, match=r"non-finite .*learning rate 1e\+06.*Lower the learning rate") as info:
        model.fit(10, "adam", lr=1e6)
    history = info.value.history
    assert history is not None and "stopped at step" in history.stop_reason
    g = model.volume().detach()
    assert bool(torch.isfinite(g).all())
    assert history.iterations == 0 and torch.equal(g, start)  # exp overflows on the first update


def test_huge_learning_rate_with_sgd_and_lbfgs_also_stops(gen):
    H = random_psf((2, 3, 3, 7, 7), gen, dtype=torch.float32)
    P = LightFieldProjector(H)
    f = torch.poisson(P(smooth_volume((2, 10, 11), gen, dtype=torch.float32, level=3.0)), generator=gen)
    for name in ("sgd", "lbfgs"):
        model = GradientReconstruction(P, f, nonnegativity="exp")
        with pytest.raises(NonFiniteError, match="learning rate"):
            model.fit(5, name, lr=1e8)
        assert bool(torch.isfinite(model.volume()).all())


# -- data, batches, dtypes -----------------------------------------------------------------------


def test_batched_and_unbatched_agree(gen):
    H = random_psf((2, 3, 3, 7, 7), gen)
    P = LightFieldProjector(H, background=0.3)
    truths = [smooth_volume((2, 9, 10), gen, level=lv) for lv in (1.0, 20.0)]
    images = torch.stack([torch.poisson(P(t), generator=gen) for t in truths])
    batched = GradientReconstruction(P, images, regularizer=RegularizerConfig(tv=0.01))
    assert batched.latent.shape == (2, 2, 9, 10)
    h_batched = batched.fit(15, "adam", lr=0.1)
    singles = []
    total = np.zeros(15)
    for b in range(2):
        m = GradientReconstruction(P, images[b], regularizer=RegularizerConfig(tv=0.01))
        assert m.latent.shape == (2, 9, 10)
        total += np.array(m.fit(15, "adam", lr=0.1).loss)
        singles.append(m.volume().detach())
    assert torch.allclose(batched.volume().detach(), torch.stack(singles), rtol=1e-13, atol=0)
    assert np.allclose(h_batched.loss, total, rtol=1e-13, atol=0)
    assert batched.expected_image().shape == images.shape


def test_float16_data_are_computed_in_float32_and_reported(gen):
    H = random_psf((2, 3, 3, 7, 7), gen, dtype=torch.float32)
    P = LightFieldProjector(H)
    f = torch.poisson(P(smooth_volume((2, 10, 11), gen, dtype=torch.float32, level=3.0)), generator=gen)
    model = GradientReconstruction(P, f.to(torch.float16))
    history = model.fit(3, "adam")
    assert model.compute_dtype == torch.float32 and model.volume().dtype == torch.float32
    assert history.input_dtype == "float16" and history.compute_dtype == "float32"
    assert any("float16" in n and "float32" in n for n in history.notes)
    plain = GradientReconstruction(P, f)
    assert plain.fit(1, "adam").notes == []
    bf16 = GradientReconstruction(P, f.to(torch.bfloat16))
    assert bf16.input_dtype == "bfloat16" and bf16.compute_dtype == torch.float32


@pytest.mark.parametrize("shape", [(1, 1), (6, 5), (2, 4, 7)])
@pytest.mark.parametrize("compute", [torch.float32, torch.float64])
@pytest.mark.parametrize("given", [torch.float16, torch.uint8, torch.int64, torch.float64])
def test_dtypes_on_several_shapes(shape, compute, given, gen):
    """Any real input dtype is computed in the projector's dtype, with the same objective and
    gradient as the converted data; the notes say when the dtype changed."""
    P = LightFieldProjector(random_psf((2, 3, 3, 3, 3), gen, compute), background=0.5)
    data = torch.randint(1, 50, shape, generator=gen).to(given)
    model = GradientReconstruction(P, data)
    assert model.data.dtype == compute and model.volume().dtype == compute
    assert model.volume().shape == (*shape[:-2], 2, *shape[-2:])
    assert (model.notes != []) == (given != compute)
    reference = GradientReconstruction(P, data.to(compute))
    model().backward()
    reference().backward()
    assert torch.equal(model.latent.grad, reference.latent.grad)


def test_bad_data_are_refused(problem):
    P, truth, f = problem
    bad = f.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        GradientReconstruction(P, bad)
    with pytest.raises(ValueError, match="negative"):
        GradientReconstruction(P, f - f.max())
    with pytest.raises(ValueError, match="no counts"):
        GradientReconstruction(P, torch.zeros_like(f))
    with pytest.raises(ValueError, match="init has shape"):
        GradientReconstruction(P, f, init=torch.ones(3, 10, 11, dtype=F64))
    with pytest.raises(ValueError, match="nonnegative"):
        GradientReconstruction(P, f, init=-truth)
    with pytest.raises(ValueError, match="loss"):
        GradientReconstruction(P, f, loss="l2")
    P_bg = LightFieldProjector(P.H, background=torch.ones((12, 12), dtype=F64))
    with pytest.raises(ValueError, match=r"background image has shape \(12, 12\) but the image is \(10, 11\)"):
        GradientReconstruction(P_bg, f)


def test_user_start_volume_and_set_data(problem):
    P, truth, f = problem
    model = GradientReconstruction(P, f, init=truth, nonnegativity="softplus")
    assert torch.allclose(model.volume().detach(), truth, rtol=1e-14, atol=0)
    model.set_data(f + 1.0)
    assert torch.equal(model.data[0], f + 1.0)
    with pytest.raises(ValueError, match="shape"):
        model.set_data(f[:5])


@pytest.mark.parametrize("nonnegativity", NONNEGATIVITY)
def test_set_data_keeps_the_volume(problem, nonnegativity):
    """New data give a new reference scale s; the volume g = s · φ(θ) must stay what it was."""
    P, truth, f = problem
    model = GradientReconstruction(P, f, init=truth, nonnegativity=nonnegativity)
    opt = torch.optim.Adam(model.parameters(), lr=0.05)
    model.step(opt)
    before = model.volume().detach().clone()
    scale_before = model.scale.clone()
    model.set_data(3.0 * f)
    assert float((model.scale / scale_before).min()) > 2.5  # the scale did change
    assert torch.allclose(model.volume().detach(), before, rtol=1e-12, atol=0)
    model.step(opt)  # the optimizer still drives the same parameter
    assert not torch.equal(model.volume().detach(), before)


def test_projector_is_used_not_copied_or_saved(problem):
    P, truth, f = problem
    model = GradientReconstruction(P, f)
    assert model.projector is P
    assert list(model.state_dict()) == ["latent"]


def test_reconstruct_gradient_convenience(noiseless):
    P, truth, f = noiseless
    volume, history = reconstruct_gradient(P, f, steps=10, optimizer="adam", nonnegativity="square")
    assert volume.shape == truth.shape and not volume.requires_grad and history.iterations == 10


def test_poisson_nll_gradient_is_finite_where_model_and_data_are_zero(gen):
    """A dark pixel that the model also predicts dark: the term is μ, with gradient 1, not NaN."""
    from lfdeconv.reconstruct import poisson_nll

    mu = torch.tensor([0.0, 0.0, 2.0, 3.0], dtype=F64, requires_grad=True)
    f = torch.tensor([0.0, 1.0, 0.0, 4.0], dtype=F64)
    value = poisson_nll(mu[[0, 2, 3]], f[[0, 2, 3]])
    assert float(value.detach()) == pytest.approx(2.0 + 3.0 - 4.0 * np.log(3.0), rel=1e-15)
    value.backward()
    assert mu.grad.tolist() == pytest.approx([1.0, 0.0, 1.0, 1.0 - 4.0 / 3.0], rel=1e-15)
    assert float(poisson_nll(mu.detach(), f)) == float("inf")  # μ = 0 where f > 0
    # through the reconstruction: no background, no floor, a start volume with a dark region
    H = random_psf((1, 3, 3, 3, 3), gen)
    P = LightFieldProjector(H)
    truth = torch.zeros((1, 12, 12), dtype=F64)
    truth[:, :6] = 1.0
    data = P(truth)
    assert bool((data[-3:] == 0).all())
    model = GradientReconstruction(P, data, init=truth, nonnegativity="clamp", intensity_floor=0.0)
    model.objective().total.backward()
    assert bool(torch.isfinite(model.latent.grad).all())


def test_gradient_history_names_and_deprecated_aliases():
    import lfdeconv.reconstruct as rec
    from lfdeconv.reconstruct import GradientHistory

    h = GradientHistory(loss=[3.0, 2.0], stop_reason="callback asked to stop after step 1")
    assert h.iterations == 2
    with pytest.warns(DeprecationWarning, match="iterations"):
        assert h.steps == 2
    with pytest.warns(DeprecationWarning, match="stop_reason"):
        assert h.stopped == "callback asked to stop after step 1"
    with pytest.warns(DeprecationWarning, match="stop_reason"):
        assert GradientHistory().stopped is None  # "" (ran every step) reads as the old None
    with pytest.warns(DeprecationWarning, match="GradientHistory"):
        assert rec.FitHistory is GradientHistory
