"""The projector: forward against the definition, back projection against autograd, dot tests, errors."""
from __future__ import annotations

import functools

import numpy as np
import pytest
import torch

import lfdeconv
from lfdeconv import LightFieldProjector, transpose_psf
from lfdeconv.projector.correlate import depth_to_space, polyphase_correlate, space_to_depth
from lfdeconv.projector.direct import back_project_direct, forward_project_direct
from lfdeconv.projector.taps import axis_taps
from lfdeconv.core.adjoint import autograd_adjoint, dot_test

from tests.conftest import random_psf

# (PSF shape, image size): sizes the period does not divide, even kernels, n_s < n_x, kernel > image,
# kernel smaller than the period in both axes, a one-pixel image, an image smaller than one period
CASES = [
    ((2, 5, 4, 3, 2), (11, 9)),
    ((1, 3, 3, 5, 5), (1, 1)),
    ((2, 6, 6, 4, 4), (2, 3)),
    ((2, 3, 3, 7, 7), (12, 12)),
    ((2, 3, 5, 9, 7), (10, 13)),
    ((1, 5, 3, 9, 4), (7, 8)),
    ((3, 2, 2, 3, 3), (5, 5)),
    ((1, 1, 1, 1, 1), (3, 4)),
    ((2, 4, 6, 11, 3), (9, 20)),
    ((1, 4, 4, 6, 6), (9, 11)),
    ((2, 3, 3, 15, 15), (4, 5)),
]


@pytest.mark.parametrize("shape,image", CASES)
def test_forward_matches_direct_definition(shape, image, gen):
    H = random_psf(shape, gen)
    g = torch.rand((shape[0], *image), generator=gen, dtype=torch.float64)
    P = LightFieldProjector(H)
    out = P(g)
    assert out.shape == image
    ref = forward_project_direct(g, H)
    assert torch.allclose(out, ref, rtol=0, atol=1e-13 * float(ref.abs().max()))


@pytest.mark.parametrize("shape,image", CASES)
def test_backproject_matches_direct_definition_with_Ht(shape, image, gen):
    H = random_psf(shape, gen)
    f = torch.rand(image, generator=gen, dtype=torch.float64)
    P = LightFieldProjector(H)
    ref = back_project_direct(f, transpose_psf(H))
    out = P.back_project(f)
    assert out.shape == (shape[0], *image)
    assert torch.allclose(out, ref, rtol=0, atol=1e-13 * float(ref.abs().max()))


def _conv2d_forward(P: LightFieldProjector, volume: torch.Tensor) -> torch.Tensor:
    """The plain polyphase forward of docs/theory.md#the-polyphase-projector as one ``F.conv2d``, differentiated by autograd itself."""
    n_y, n_x = P.period
    ty, tx = axis_taps(n_y, P.shape.n_t), axis_taps(n_x, P.shape.n_s)
    Y, X = volume.shape[-2:]
    Ay, Ax = -(-Y // n_y), -(-X // n_x)
    x = torch.nn.functional.pad(volume[None], (0, Ax * n_x - X, 0, Ay * n_y - Y))
    x = space_to_depth(x, P.period)
    x = torch.nn.functional.pad(x, (tx.d_max, -tx.d_min, ty.d_max, -ty.d_min))
    y = torch.nn.functional.conv2d(x, P.weight_forward.permute(2, 3, 0, 1))
    return depth_to_space(y, P.period)[0, 0, :Y, :X]


@pytest.mark.parametrize("shape,image", CASES)
def test_backproject_equals_autograd_vjp(shape, image, gen):
    """Autograd's own VJP of the plain polyphase forward (the conv2d form, and the tap loop) is ``backproject``."""
    H = random_psf(shape, gen)
    P = LightFieldProjector(H)
    g = torch.rand((shape[0], *image), generator=gen, dtype=torch.float64)
    f = torch.randn(image, generator=gen, dtype=torch.float64)
    ours = P.back_project(f)
    plain_loop = lambda v: lfdeconv.forward_project(v[None], P.weight_forward, P.period, P.shape.kernel)[0]
    for plain in (_conv2d_forward, lambda _, v: plain_loop(v)):
        assert torch.allclose(plain(P, g), P.forward_project(g), rtol=1e-13, atol=1e-13 * float(P.forward_project(g).abs().max()))
        vjp = autograd_adjoint(lambda v: plain(P, v), g, f)
        assert float((ours - vjp).abs().max()) < 1e-12 * float(vjp.abs().max())


@pytest.mark.parametrize("shape,image", CASES)
def test_project_and_backproject_are_one_autograd_pair(shape, image, gen):
    """The VJP of ``project`` is ``backproject`` (the exact Ht) and vice versa, bit for bit."""
    P = LightFieldProjector(random_psf(shape, gen))
    g = torch.rand((shape[0], *image), generator=gen, dtype=torch.float64)
    f = torch.randn(image, generator=gen, dtype=torch.float64)
    assert torch.equal(autograd_adjoint(P.forward_project, g, f), P.back_project(f))
    assert torch.equal(autograd_adjoint(P.back_project, f, g), P.forward_project(g))


@pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated:DeprecationWarning")  # inside torch.func.jvp
def test_autograd_pair_passes_gradcheck_twice(gen):
    P = LightFieldProjector(random_psf((2, 3, 2, 5, 3), gen))
    gr = torch.rand((2, 4, 5), generator=gen, dtype=torch.float64, requires_grad=True)
    fr = torch.rand((4, 5), generator=gen, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(P.forward_project, (gr,))
    assert torch.autograd.gradcheck(P.back_project, (fr,))
    assert torch.autograd.gradgradcheck(lambda v: P.forward_project(v) ** 2, (gr,))
    # forward mode: the JVP of a linear operator is the operator
    g, f = gr.detach(), fr.detach()
    assert torch.equal(torch.func.jvp(P.forward_project, (g,), (2 * g,))[1], P.forward_project(2 * g))
    assert torch.equal(torch.func.jvp(P.back_project, (f,), (f,))[1], P.back_project(f))


def test_autograd_pair_saves_no_activations(gen):
    """A gradient step through the pair keeps no tensor for the backward pass (plain autograd keeps shifted copies)."""
    P = LightFieldProjector(random_psf((2, 3, 3, 9, 9), gen))
    g = torch.rand((2, 12, 12), generator=gen, dtype=torch.float64, requires_grad=True)
    saved = []
    with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(t.shape) or t, lambda t: t):
        loss = P.forward_project(g).sum() + P.back_project(P.forward_project(g)).sum()
    assert saved == []
    loss.backward()
    expected = P.back_project(torch.ones((12, 12), dtype=torch.float64)) + P.back_project(P.forward_project(torch.ones_like(g)))
    assert torch.allclose(g.grad, expected, rtol=1e-13)


def test_prevedel_mode_still_differentiates_to_the_true_adjoint(gen):
    """The prevedel Ht is not the adjoint, so it must not be the gradient: autograd's VJP stays exact."""
    H = random_psf((1, 5, 5, 15, 15), gen)
    with pytest.warns(lfdeconv.CompatibilityWarning):
        P = LightFieldProjector(H, transpose_mode="prevedel")
    g = torch.rand((1, 20, 20), generator=gen, dtype=torch.float64)
    f = torch.randn((20, 20), generator=gen, dtype=torch.float64)
    exact = LightFieldProjector(H).back_project(f)
    assert torch.allclose(autograd_adjoint(P.forward_project, g, f), exact, rtol=1e-12, atol=1e-12)
    assert not torch.allclose(P.back_project(f), exact)


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-14), (torch.float32, 1e-6)])
@pytest.mark.parametrize("shape,image", CASES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dot_test(shape, image, dtype, tol, seed):
    gen = torch.Generator().manual_seed(seed)
    P = LightFieldProjector(random_psf(shape, gen, dtype))
    for data in ("gaussian", "nonnegative"):
        draw = torch.randn if data == "gaussian" else torch.rand
        g = draw((shape[0], *image), generator=gen, dtype=dtype)
        f = draw(image, generator=gen, dtype=dtype)
        err = dot_test(P.forward_project, P.back_project, g, f)
        assert err <= tol, f"{data}: {err}"


def test_dot_test_catches_a_wrong_adjoint(gen):
    """The prevedel compatibility Ht is not the adjoint, nor is a per-class kernel flip: the dot test sees both."""
    H = random_psf((1, 5, 5, 15, 15), gen)
    with pytest.warns(lfdeconv.CompatibilityWarning):
        P_compat = LightFieldProjector(H, transpose_mode="prevedel")
    g = torch.randn((1, 20, 20), generator=gen, dtype=torch.float64)
    f = torch.randn((20, 20), generator=gen, dtype=torch.float64)
    assert dot_test(P_compat.forward_project, P_compat.back_project, g, f) > 1e-2
    naive_Ht = H.flip(-1, -2)  # the classic trap: flip each class's kernel, keep the classes
    w = lfdeconv.polyphase_weight(naive_Ht, depth_in_input=False)
    P = LightFieldProjector(H)
    naive_back = lambda y: lfdeconv.back_project(y[None], w, P.period, (15, 15))[0]
    assert dot_test(P.forward_project, naive_back, g, f) > 1e-2
    assert dot_test(P.forward_project, P.back_project, g, f) < 1e-14


def test_batched_equals_unbatched(gen):
    H = random_psf((2, 3, 4, 7, 9), gen)
    P = LightFieldProjector(H, background=0.5)
    g = torch.rand((3, 2, 10, 11), generator=gen, dtype=torch.float64)
    out = P(g)
    assert out.shape == (3, 10, 11)
    for b in range(3):
        assert torch.equal(out[b], P(g[b]))
    back = P.back_project(out)
    assert back.shape == (3, 2, 10, 11)
    for b in range(3):
        assert torch.allclose(back[b], P.back_project(out[b]), rtol=1e-14, atol=0)


def test_background_stays_in_the_model(gen):
    H = random_psf((1, 3, 3, 5, 5), gen)
    g = torch.rand((1, 6, 6), generator=gen, dtype=torch.float64)
    b_img = torch.rand((6, 6), generator=gen, dtype=torch.float64)
    assert torch.allclose(LightFieldProjector(H, background=2.0)(g), LightFieldProjector(H)(g) + 2.0)
    P = LightFieldProjector(H, background=b_img)
    assert torch.allclose(P(g), P.forward_project(g) + b_img)
    with pytest.raises(ValueError, match="background image has shape"):
        P(torch.rand((1, 7, 6), dtype=torch.float64))


def test_gradcheck_volume_and_psf(gen):
    H = torch.nn.Parameter(random_psf((2, 2, 3, 3, 5), gen))
    P = LightFieldProjector(H)
    g = torch.rand((2, 4, 5), generator=gen, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: P(v), (g,))
    assert torch.autograd.gradcheck(lambda v: P.back_project(v), (torch.rand((4, 5), generator=gen, dtype=torch.float64, requires_grad=True),))
    # gradient with respect to the PSF, through forward and through Ht in the back projection
    g0 = g.detach()
    f0 = torch.rand((4, 5), generator=gen, dtype=torch.float64)

    def via_psf(h):
        Q = LightFieldProjector(h)
        return Q(g0).sum() + (Q.back_project(f0) ** 2).sum()

    assert torch.autograd.gradcheck(via_psf, (H,))


def test_module_device_dtype_and_state(gen):
    H = random_psf((1, 3, 3, 5, 5), gen)
    P = LightFieldProjector(H).to(torch.float32)
    assert P.dtype == torch.float32 and P.weight_forward.dtype == torch.float32
    g = torch.rand((1, 6, 6), generator=gen)
    assert P(g).dtype == torch.float32
    assert list(P.state_dict()) == ["H"]  # derived weights are not saved
    assert "period=(3, 3)" in repr(P)


def test_loading_a_state_dict_rebuilds_the_weights(gen):
    """The weights are derived from H and not saved: loading another H must change what is projected."""
    H1, H2 = random_psf((2, 3, 3, 5, 5), gen), random_psf((2, 3, 3, 5, 5), gen)
    reference = LightFieldProjector(H2)
    P = LightFieldProjector(H1.clone())
    P.load_state_dict(reference.state_dict())
    g = torch.rand((2, 7, 8), generator=gen, dtype=torch.float64)
    f = torch.rand((7, 8), generator=gen, dtype=torch.float64)
    assert torch.equal(P.H, H2)
    assert torch.equal(P(g), reference(g)) and torch.equal(P.back_project(f), reference.back_project(f))
    # a float32 projector loading a float64 state dict keeps its dtype
    P32 = LightFieldProjector(H1.float())
    P32.load_state_dict(reference.state_dict())
    assert P32.weight_forward.dtype == torch.float32
    assert torch.allclose(P32(g.float()).double(), reference(g), rtol=1e-5)


def test_numpy_psf_is_accepted(rng):
    H = rng.random((1, 3, 3, 5, 5)).astype(np.float32)
    P = LightFieldProjector(H)
    assert P.dtype == torch.float32
    assert P(torch.ones((1, 6, 6))).shape == (6, 6)


def test_sensitivity_is_backprojection_of_ones(gen):
    H = random_psf((2, 3, 3, 5, 5), gen)
    P = LightFieldProjector(H)
    s = P.sensitivity((9, 9))
    assert torch.allclose(s, P.back_project(torch.ones((9, 9), dtype=torch.float64)))
    # interior voxels see the whole kernel: sensitivity = kernel sum of their class
    assert torch.allclose(s[:, 4, 4], H[:, 1, 1].sum(dim=(-1, -2)))


def test_bad_input_errors(gen):
    H = random_psf((2, 3, 3, 5, 5), gen)
    P = LightFieldProjector(H)
    with pytest.raises(ValueError, match=r"volume must be \(n_z, Y, X\) or \(B, n_z, Y, X\); got 2-D"):
        P(torch.zeros((6, 6), dtype=torch.float64))
    with pytest.raises(ValueError, match="volume has 3 depths but the PSF has n_z=2"):
        P(torch.zeros((3, 6, 6), dtype=torch.float64))
    with pytest.raises(ValueError, match=r"image must be \(Y, X\) or \(B, Y, X\); got 4-D"):
        P.back_project(torch.zeros((1, 1, 6, 6), dtype=torch.float64))
    with pytest.raises(TypeError, match="has dtype torch.int64"):
        P(torch.zeros((2, 6, 6), dtype=torch.int64))
    with pytest.raises(TypeError, match="projector is torch.float64"):
        P(torch.zeros((2, 6, 6), dtype=torch.float32))
    with pytest.raises(ValueError, match="must be 5-D"):
        LightFieldProjector(torch.zeros((3, 3, 5, 5)))
    with pytest.raises(ValueError, match="is on meta but the projector is on cpu"):
        P(torch.zeros((2, 6, 6), dtype=torch.float64, device="meta"))
    bad = H.clone()
    bad[0, 0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        LightFieldProjector(bad)
    bad[0, 0, 0, 0, 0] = -1.0
    with pytest.raises(ValueError, match="negative values"):
        LightFieldProjector(bad)
    with pytest.raises(TypeError, match="must be floating point"):
        LightFieldProjector(torch.ones((1, 3, 3, 5, 5), dtype=torch.int32))
    with pytest.raises(ValueError, match="background must be finite and nonnegative"):
        LightFieldProjector(H, background=-1.0)
    with pytest.raises(ValueError, match="background must be a scalar or an image"):
        LightFieldProjector(H, background=torch.zeros(3))


@pytest.mark.parametrize("batch", [1, 3])
def test_tap_matmul_correlation_equals_conv2d(batch, gen):
    x = torch.randn((batch, 6, 9, 11), generator=gen, dtype=torch.float64)
    w = torch.randn((3, 4, 5, 6), generator=gen, dtype=torch.float64)  # (T_y, T_x, C_out, C_in)
    ref = torch.nn.functional.conv2d(x, w.permute(2, 3, 0, 1))
    out = polyphase_correlate(x, w)
    assert out.shape == ref.shape == (batch, 5, 7, 8)
    assert torch.allclose(out, ref, rtol=1e-13, atol=1e-13)
    # and its gradients (the tracked branch)
    xg, wg = x.clone().requires_grad_(), w.clone().requires_grad_()
    cot = torch.randn(ref.shape, generator=gen, dtype=torch.float64)
    gx, gw = torch.autograd.grad(polyphase_correlate(xg, wg), (xg, wg), cot)
    rx, rw = torch.autograd.grad(torch.nn.functional.conv2d(xg, wg.permute(2, 3, 0, 1)), (xg, wg), cot)
    assert torch.allclose(gx, rx, rtol=1e-12, atol=1e-12) and torch.allclose(gw, rw, rtol=1e-12, atol=1e-12)


def test_nbytes_counts_psf_and_weights(gen):
    H = random_psf((2, 3, 3, 7, 7), gen)
    P = LightFieldProjector(H)
    expected = (H.numel() + P.weight_forward.numel() + P.weight_back.numel()) * 8
    assert P.nbytes == expected


def test_gradient_reaches_a_psf_that_requires_grad_without_being_a_parameter(gen):
    """A PSF computed by differentiable code (a non-leaf) or a plain leaf with requires_grad gets its gradient."""
    raw = random_psf((2, 2, 3, 3, 5), gen).requires_grad_(True)
    g = torch.rand((2, 4, 5), generator=gen, dtype=torch.float64)
    f = torch.rand((4, 5), generator=gen, dtype=torch.float64)

    def loss(P):
        return P(g).sum() + (P.back_project(f) ** 2).sum()

    reference = torch.nn.Parameter(2.0 * raw.detach())
    loss(LightFieldProjector(reference)).backward()
    expected = 2.0 * reference.grad  # d/d raw of H = 2 raw
    loss(LightFieldProjector(2.0 * raw)).backward()  # non-leaf PSF
    assert raw.grad is not None and torch.allclose(raw.grad, expected, rtol=1e-12, atol=0)
    leaf = (2.0 * raw.detach()).requires_grad_(True)
    P = LightFieldProjector(leaf)
    assert P.psf_requires_grad and P.H is leaf
    loss(P).backward()
    assert leaf.grad is not None and torch.allclose(leaf.grad, reference.grad, rtol=1e-12, atol=0)


# -- the gain, the conventional names, moves, degenerate PSFs -----------------------------------


def _gain(shape, gen):
    return 0.2 + 1.6 * torch.rand(shape, generator=gen, dtype=torch.float64)


@pytest.mark.parametrize("gain_shape", [(11, 9), (1, 9), (11, 1), ()])
def test_gain_is_part_of_the_linear_operator(gain_shape, gen):
    H = random_psf((2, 5, 4, 3, 2), gen)
    gain = _gain(gain_shape, gen)
    P = LightFieldProjector(H, background=0.7, gain=gain)
    plain = LightFieldProjector(H)
    g = torch.rand((2, 11, 9), generator=gen, dtype=torch.float64)
    f = torch.randn((11, 9), generator=gen, dtype=torch.float64)
    assert torch.equal(P.forward_project(g, apply_gain=False), plain.forward_project(g))
    assert torch.equal(P.back_project(f, apply_gain=False), plain.back_project(f))
    assert torch.allclose(P.forward_project(g), gain * plain.forward_project(g), rtol=1e-15, atol=0)
    assert torch.allclose(P(g), gain * plain.forward_project(g) + 0.7, rtol=1e-15, atol=0)
    assert torch.allclose(P.back_project(f), plain.back_project(gain * f), rtol=1e-15, atol=0)
    ones = torch.ones((11, 9), dtype=torch.float64)
    assert torch.allclose(P.sensitivity((11, 9)), plain.back_project(gain * ones), rtol=1e-15, atol=0)
    assert dot_test(P.forward_project, P.back_project, g, f) < 1e-14
    assert torch.allclose(autograd_adjoint(P.forward_project, g, f), P.back_project(f), rtol=1e-14, atol=0)
    assert torch.allclose(autograd_adjoint(P.back_project, f, g), P.forward_project(g), rtol=1e-14, atol=0)
    batch = torch.stack([g, 2 * g])
    assert torch.allclose(P.forward_project(batch)[1], P.forward_project(2 * g), rtol=1e-14, atol=0)


def test_gain_dot_test_catches_a_missing_gain(gen):
    P = LightFieldProjector(random_psf((2, 3, 3, 7, 7), gen), gain=_gain((12, 12), gen))
    g = torch.randn((2, 12, 12), generator=gen, dtype=torch.float64)
    f = torch.randn((12, 12), generator=gen, dtype=torch.float64)
    no_gain = functools.partial(P.back_project, apply_gain=False)
    assert dot_test(P.forward_project, no_gain, g, f) > 1e-4  # Hᵀ alone is not the adjoint of gain·H (1e10 × the exact error)
    assert dot_test(P.forward_project, P.back_project, g, f) < 1e-14


def test_gain_errors_and_moves(gen):
    H = random_psf((1, 3, 3, 5, 5), gen)
    with pytest.raises(ValueError, match="non-finite"):
        LightFieldProjector(H, gain=torch.tensor([[1.0, float("nan")]]))
    with pytest.raises(ValueError, match="negative values"):
        LightFieldProjector(H, gain=-torch.ones((4, 4)))
    with pytest.raises(ValueError, match=r"scalar or an image \(Y, X\)"):
        LightFieldProjector(H, gain=torch.ones((2, 4, 4)))
    with pytest.raises(TypeError, match="real image"):
        LightFieldProjector(H, gain=torch.ones((4, 4), dtype=torch.complex64))
    with pytest.raises(TypeError, match="gain must be None, a number or an image"):
        LightFieldProjector(H, gain="flat.tif")
    P = LightFieldProjector(H, gain=np.full((6, 6), 2, dtype=np.uint16))  # integer images are accepted
    assert P.gain.dtype == torch.float64
    with pytest.raises(ValueError, match=r"gain has shape \(6, 6\) but the image is \(7, 6\)"):
        P(torch.rand((1, 7, 6), dtype=torch.float64))
    with pytest.raises(ValueError, match=r"gain has shape \(6, 6\) but the image is \(6, 5\)"):
        P.back_project(torch.rand((6, 5), dtype=torch.float64))
    P32 = P.to(torch.float32)
    assert P32.gain.dtype == torch.float32
    assert "gain=(6, 6)" in repr(P)
    # dead pixels (gain 0) are allowed: they record nothing and are never seen
    dead = torch.ones((6, 6), dtype=torch.float64)
    dead[2, 3] = 0
    Q = LightFieldProjector(H, gain=dead)
    assert float(Q(torch.rand((1, 6, 6), generator=gen, dtype=torch.float64))[2, 3]) == 0.0


def test_adjoint_view_and_conventional_names(gen):
    P = LightFieldProjector(random_psf((2, 3, 3, 5, 5), gen), gain=_gain((7, 8), gen))
    g = torch.rand((2, 7, 8), generator=gen, dtype=torch.float64)
    f = torch.rand((7, 8), generator=gen, dtype=torch.float64)
    for view in (P.T, P.adjoint()):
        assert torch.equal(view(f), P.back_project(f)) and torch.equal(view.forward_project(f), P.back_project(f))
        assert torch.equal(view.back_project(g), P.forward_project(g))
        assert view.T is P and view.adjoint() is P
    assert dot_test(P.T.back_project, P.T.forward_project, g, f) < 1e-14


def test_old_operator_names_are_deprecated_aliases(gen):
    """``project``/``backproject`` (no gain), ``A``/``A_adjoint`` and ``transposed_psf`` warn and give the same tensors."""
    P = LightFieldProjector(random_psf((2, 3, 3, 5, 5), gen), gain=_gain((7, 8), gen))
    g = torch.rand((2, 7, 8), generator=gen, dtype=torch.float64)
    f = torch.rand((7, 8), generator=gen, dtype=torch.float64)
    cases = [
        (lambda: P.project(g), P.forward_project(g, apply_gain=False), "forward_project"),
        (lambda: P.backproject(f), P.back_project(f, apply_gain=False), "back_project"),
        (lambda: P.A(g), P.forward_project(g), "forward_project"),
        (lambda: P.A_adjoint(f), P.back_project(f), "back_project"),
        (lambda: P.T.A(f), P.T.forward_project(f), "forward_project"),
        (lambda: P.T.A_adjoint(g), P.T.back_project(g), "back_project"),
        (lambda: P.transposed_psf(), P.transpose_psf(), "transpose_psf"),
    ]
    for old, new, name in cases:
        with pytest.warns(DeprecationWarning, match=name):
            out = old()
        assert torch.equal(out, new)
    assert not torch.equal(P.forward_project(g), P.forward_project(g, apply_gain=False))  # the gain is applied


@pytest.mark.filterwarnings("ignore:Complex modules")
def test_a_failed_move_changes_nothing(gen, monkeypatch):
    """``.to()`` is all or nothing: a conversion that fails part-way leaves every tensor where it was."""
    H = random_psf((1, 3, 3, 5, 5), gen)
    P = LightFieldProjector(H, background=torch.rand((6, 6), generator=gen, dtype=torch.float64), gain=_gain((6, 6), gen))
    g = torch.rand((1, 6, 6), generator=gen, dtype=torch.float64)
    before = P(g)
    with pytest.raises(TypeError, match="real floating-point"):
        P.to(torch.complex128)
    assert all(t.dtype == torch.float64 for t in P.buffers())
    assert torch.equal(P(g), before)
    # a failure after the tensors were converted (here: the check of the converted weights)
    monkeypatch.setattr(P, "_flush_subnormal_weights", lambda: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        P.to(torch.float32)
    monkeypatch.undo()
    assert all(t.dtype == torch.float64 for t in P.buffers())
    assert torch.equal(P(g), before)
    # a parameter PSF is restored too
    Q = LightFieldProjector(torch.nn.Parameter(H.clone()))
    with pytest.raises(TypeError):
        Q.to(torch.complex128)
    assert Q.H.dtype == torch.float64 and isinstance(Q.H, torch.nn.Parameter)


def test_move_to_meta_is_complete(gen):
    """A meta projector (shapes only) is made whole; it used to fail half-way and leave a broken projector."""
    P = LightFieldProjector(random_psf((2, 3, 3, 5, 5), gen), background=0.5).to("meta")
    assert all(t.device.type == "meta" for t in P.buffers())
    out = P(torch.empty((2, 7, 8), dtype=torch.float64, device="meta"))
    assert out.shape == (7, 8) and out.device.type == "meta"


@pytest.mark.parametrize("dtype,scale", [(torch.float64, 0.0), (torch.float32, 0.0), (torch.float32, 1e-40)])
def test_a_psf_that_sees_nothing_is_refused(dtype, scale, gen):
    H = random_psf((2, 3, 3, 5, 5), gen, dtype) * scale
    with pytest.raises(ValueError, match="all zeros" if scale == 0 else "below the smallest normal"):
        LightFieldProjector(H)
    with pytest.raises(ValueError, match="sees nothing"):
        lfdeconv.validate_psf(H)


def test_a_psf_that_becomes_subnormal_in_float32_is_refused_and_kept(gen):
    """A float64 PSF at 1e-40 converted to float32 would be all zeros after the flush; the move is refused."""
    P = LightFieldProjector(random_psf((1, 3, 3, 5, 5), gen) * 1e-40)
    with pytest.raises(ValueError, match="smallest normal torch.float32"):
        P.to(torch.float32)
    assert P.dtype == torch.float64 and bool(P.weight_forward.any())
    with pytest.raises(ValueError, match="sees nothing|smallest normal"):
        lfdeconv.projector.scene.Scene().build_projector(random_psf((1, 3, 3, 5, 5), gen) * 1e-40, dtype=torch.float32)


def test_richardson_lucy_with_the_gain_recovers_the_truth(gen):
    """Data taken through pixels of known, uneven gain: RL with the gain in the model beats RL that ignores it."""
    from lfdeconv import RichardsonLucy

    H = random_psf((2, 3, 3, 7, 7), gen) ** 4  # peaked kernels
    truth = torch.zeros((2, 18, 18), dtype=torch.float64)
    truth[:, 4:14, 5:13] = 1 + torch.rand((2, 10, 8), generator=gen, dtype=torch.float64)
    gain = 0.3 + 1.4 * torch.rand((18, 18), generator=gen, dtype=torch.float64)  # a flat field of ±70 %
    image = LightFieldProjector(H, background=0.1, gain=gain)(truth)  # noiseless
    err = {}
    for name, g in (("with", gain), ("without", None)):
        P = LightFieldProjector(H, background=0.1, gain=g)
        vol = RichardsonLucy(P, max_iter=200).reconstruct(image).volume
        err[name] = float((P(vol) - image).norm() / image.norm()), float((vol - truth).norm() / truth.norm())
    # the model with the gain fits the data it made and finds the volume; the one without cannot
    # (measured: data residual 2.0e-3 vs 0.24, volume error 0.056 vs 1.2)
    assert err["with"][0] < 0.1 * err["without"][0]
    assert err["with"][1] < 0.2 * err["without"][1]


def test_richardson_lucy_sensitivity_follows_the_gain(gen):
    """RL caches Hᵀ gain; a new gain (or one edited in place) must give the new sensitivity."""
    from lfdeconv import RichardsonLucy

    P = LightFieldProjector(random_psf((1, 3, 3, 5, 5), gen))
    rl = RichardsonLucy(P, max_iter=1)
    plain = rl.sensitivity((6, 6)).clone()
    P.set_gain(torch.full((6, 6), 2.0, dtype=torch.float64))
    assert torch.allclose(rl.sensitivity((6, 6)), 2 * plain, rtol=1e-14)
    P.gain.mul_(2)
    assert torch.allclose(rl.sensitivity((6, 6)), 4 * plain, rtol=1e-14)


@pytest.mark.parametrize("shape,period", [((2, 5, 4, 9, 12), None), ((3, 7, 7, 21, 20), None), ((2, 3, 3, 11, 11), (5, 5)),
                                          ((1, 2, 3, 8, 9), (7, 5)), ((2, 4, 4, 1, 1), None)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_compiled_polyphase_weight_equals_the_torch_gather(shape, period, dtype, gen):
    """The compiled gather and the torch gather build the same weights, value for value, both directions."""
    import lfdeconv.projector.weights as fn
    from lfdeconv.core.voxel_grid import voxel_grid

    H = torch.rand(shape, generator=gen, dtype=torch.float64).to(dtype)
    grid = None if period is None else voxel_grid(period, shape[1:3])
    Ht = lfdeconv.transpose_psf(H, lenslet_period=None if grid is None else grid.period)
    assert fn.compiled_gather_applies(H)
    for K, forward in ((H, True), (Ht, False)):
        compiled = fn.polyphase_weight(K, forward, grid)
        H_grad = K.clone().requires_grad_(True)  # a tensor that needs a gradient takes the torch path
        assert not fn.compiled_gather_applies(H_grad)
        reference = fn.polyphase_weight(H_grad, forward, grid)
        assert compiled.shape == reference.shape and compiled.dtype == dtype
        assert torch.equal(compiled, reference.detach())


def test_adjoint_pair_functions_and_their_deprecated_names(gen):
    from lfdeconv.projector import functional as fn

    P = LightFieldProjector(random_psf((2, 3, 3, 5, 5), gen))
    pair = P._adjoint_pair()
    g = torch.rand((1, 2, 7, 8), generator=gen, dtype=torch.float64)
    f = torch.rand((1, 7, 8), generator=gen, dtype=torch.float64)
    fwd, back = fn.forward_project_pair(g, pair), fn.back_project_pair(f, pair)
    assert torch.equal(fwd[0], P.forward_project(g[0])) and torch.equal(back[0], P.back_project(f[0]))
    with pytest.warns(DeprecationWarning, match="forward_project_pair"):
        assert torch.equal(fn.project_adjoint_pair(g, pair), fwd)
    with pytest.warns(DeprecationWarning, match="back_project_pair"):
        assert torch.equal(fn.backproject_adjoint_pair(f, pair), back)
