"""Per-depth kernel support (DepthPlan, TapPrefix) and the GEMM strategies of the tap correlation.

Every skipped multiply must be a multiply by an exact zero: the projections with the plan are
checked against the direct definitions, against the unskipped path, by dot tests and by autograd.
"""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from lfdeconv import LightFieldProjector, transpose_psf
from lfdeconv.projector import correlate
from lfdeconv.projector import functional as fn
from lfdeconv.projector.direct import back_project_direct, forward_project_direct
from lfdeconv.core.adjoint import dot_test

from tests.conftest import random_psf


def sparse_psf(gen: torch.Generator, n_y: int = 3, k: int = 15, dtype=torch.float64) -> torch.Tensor:
    """Depth supports of very different sizes: full, one pixel, none, a small box, an off-centre box, full."""
    H = torch.zeros((6, n_y, n_y, k, k), dtype=dtype)
    c = k // 2
    H[0] = torch.rand((n_y, n_y, k, k), generator=gen, dtype=dtype)
    H[1, :, :, c, c] = torch.rand((n_y, n_y), generator=gen, dtype=dtype)  # a single pixel
    # H[2] stays zero: a depth no light reaches
    H[3, :, :, c - 2 : c + 3, c - 2 : c + 3] = torch.rand((n_y, n_y, 5, 5), generator=gen, dtype=dtype)
    H[4, :, :, 1:6, c:] = torch.rand((n_y, n_y, 5, k - c), generator=gen, dtype=dtype)  # zero at the outer taps of one side
    H[5] = torch.rand((n_y, n_y, k, k), generator=gen, dtype=dtype)
    return H


def unskipped(P: LightFieldProjector) -> LightFieldProjector:
    """A projector with the same PSF whose plan skips nothing and keeps the depth order."""
    Q = LightFieldProjector(P.H, lenslet_period=None if P.grid.native else P.grid.period, weights=P.weights)
    Q.plan = fn.DepthPlan(tuple(range(P.n_z)), fn.TapPrefix.full(Q.weight_forward),
                          None if Q.weight_back is None else fn.TapPrefix.full(Q.weight_back))
    with torch.no_grad():
        Q.weight_forward.copy_(fn.polyphase_weight(P.H, True, Q.grid))
        if Q.weight_back is not None:
            Q.weight_back.copy_(fn.polyphase_weight(Q.transpose_psf(), False, Q.grid))
    return Q


def test_plan_orders_depths_by_reach_and_skips_only_zeros(gen):
    H = sparse_psf(gen)
    P = LightFieldProjector(H)
    plan = P.plan
    assert plan.order[:2] == (0, 5) and plan.order[-1] == 2  # the full depths first, the empty depth last
    assert not plan.identity
    # every nonzero weight block lies inside its tap's prefix (the plan is a superset of the support)
    for w, prefix in ((P.weight_forward, plan.forward), (P.weight_back, plan.back)):
        T_y, T_x = w.shape[:2]
        skipped_any = False
        for t_y in range(T_y):
            for t_x in range(T_x):
                r, c = prefix.at(t_y, t_x)
                tap = w[t_y, t_x]
                assert not bool(tap[r:].any()) and not bool(tap[:, c:].any())
                skipped_any |= r * c < tap.numel()
        assert skipped_any
        assert prefix.macs_per_column() < T_y * T_x * w.shape[2] * w.shape[3]
    # the single-pixel depth reaches one tap per axis only at the centre, and the empty depth none
    active = fn.depth_tap_support(H)
    assert int(active[2].sum()) == 0
    assert int(active[1].sum()) < int(active[3].sum()) < int(active[0].sum())
    assert bool(active[0].all()) and bool(active[5].all())


def test_dense_psf_keeps_the_depth_order(gen):
    P = LightFieldProjector(random_psf((3, 3, 3, 7, 7), gen))
    assert P.plan.identity
    assert set(P.plan.forward.rows) == {9} and set(P.plan.forward.cols) == {27}


@pytest.mark.parametrize("image", [(11, 13), (1, 1), (4, 5), (30, 31)])
def test_sparse_supports_match_the_direct_definitions(image, gen):
    H = sparse_psf(gen)
    P = LightFieldProjector(H)
    g = torch.rand((6, *image), generator=gen, dtype=torch.float64)
    f = torch.rand(image, generator=gen, dtype=torch.float64)
    ref_f = forward_project_direct(g, H)
    ref_b = back_project_direct(f, transpose_psf(H))
    tol_f, tol_b = 1e-13 * float(ref_f.abs().max()), 1e-13 * float(ref_b.abs().max())
    assert torch.allclose(P.forward_project(g), ref_f, rtol=0, atol=tol_f)
    assert torch.allclose(P.back_project(f), ref_b, rtol=0, atol=tol_b)
    assert float((P.back_project(f)[2]).abs().max()) == 0.0  # the empty depth sees nothing
    Q = unskipped(P)
    assert torch.allclose(P.forward_project(g), Q.forward_project(g), rtol=0, atol=tol_f)
    assert torch.allclose(P.back_project(f), Q.back_project(f), rtol=0, atol=tol_b)


def test_sparse_supports_dot_test_batched_and_shared(gen):
    H = sparse_psf(gen)
    for weights in ("both", "shared"):
        P = LightFieldProjector(H, weights=weights)
        x = torch.randn((3, 6, 17, 14), generator=gen, dtype=torch.float64)
        y = torch.randn((3, 17, 14), generator=gen, dtype=torch.float64)
        assert dot_test(P.forward_project, P.back_project, x, y) < 1e-14
        batched = P.forward_project(x)
        for b in range(3):
            assert torch.allclose(batched[b], P.forward_project(x[b]), rtol=0, atol=1e-13 * float(batched.abs().max()))
        back = P.back_project(y)
        ref = back_project_direct(y[1], transpose_psf(H))
        assert torch.allclose(back[1], ref, rtol=0, atol=1e-13 * float(ref.abs().max()))


def test_sparse_supports_on_a_coarser_voxel_grid(gen):
    H = sparse_psf(gen, n_y=2, k=17)
    P = LightFieldProjector(H, lenslet_period=(5, 5))
    assert not P.plan.identity
    image = (16, 19)
    g = torch.rand(P.volume_shape(image), generator=gen, dtype=torch.float64)
    f = torch.rand(image, generator=gen, dtype=torch.float64)
    ref_f = forward_project_direct(g, H, grid=P.grid, image_shape=image)
    ref_b = back_project_direct(f, P.transpose_psf(), grid=P.grid)
    assert torch.allclose(P.forward_project(g, image), ref_f, rtol=0, atol=1e-13 * float(ref_f.abs().max()))
    assert torch.allclose(P.back_project(f), ref_b, rtol=0, atol=1e-13 * float(ref_b.abs().max()))
    x = torch.randn((2, *P.volume_shape(image)), generator=gen, dtype=torch.float64)
    y = torch.randn((2, *image), generator=gen, dtype=torch.float64)
    assert dot_test(lambda v: P.forward_project(v, image), P.back_project, x, y) < 1e-14
    S = LightFieldProjector(H, lenslet_period=(5, 5), weights="shared")
    assert torch.allclose(S.back_project(f), ref_b, rtol=0, atol=1e-13 * float(ref_b.abs().max()))


@pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated:DeprecationWarning")
def test_autograd_pair_with_a_plan_passes_gradcheck(gen):
    P = LightFieldProjector(sparse_psf(gen, k=9))
    assert not P.plan.identity
    v = torch.rand((6, 7, 8), generator=gen, dtype=torch.float64, requires_grad=True)
    f = torch.rand((7, 8), generator=gen, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(P.forward_project, (v,))
    assert torch.autograd.gradgradcheck(P.forward_project, (v,))
    assert torch.autograd.gradcheck(P.back_project, (f,))


def test_a_psf_that_requires_grad_gets_the_same_projection(gen):
    H = sparse_psf(gen, k=9)
    P = LightFieldProjector(H)
    G = LightFieldProjector(H.clone().requires_grad_())
    assert G.plan is None
    v = torch.rand((6, 10, 9), generator=gen, dtype=torch.float64)
    assert torch.allclose(G.forward_project(v), P.forward_project(v), rtol=0, atol=1e-13 * float(P.forward_project(v).abs().max()))


def test_state_dict_and_moves_keep_the_plan_right(gen):
    A, B = random_psf((6, 3, 3, 15, 15), gen), sparse_psf(gen)
    P = LightFieldProjector(A)
    assert P.plan.identity
    P.load_state_dict(LightFieldProjector(B).state_dict())
    assert P.plan == LightFieldProjector(B).plan and not P.plan.identity
    g = torch.rand((6, 12, 12), generator=gen, dtype=torch.float64)
    ref = forward_project_direct(g, B)
    assert torch.allclose(P.forward_project(g), ref, rtol=0, atol=1e-13 * float(ref.abs().max()))
    P32 = LightFieldProjector(B).to(torch.float32)
    assert P32.plan == P.plan
    out = P32.forward_project(g.float()).double()
    assert float((out - ref).abs().max()) <= 1e-5 * float(ref.abs().max())


def test_depth_order_must_be_a_permutation(gen):
    H = random_psf((3, 2, 2, 5, 5), gen)
    with pytest.raises(ValueError, match="permutation"):
        fn.polyphase_weight(H, True, depth_order=(0, 0, 1))
    w = fn.polyphase_weight(H, True, depth_order=(2, 0, 1))
    ref = fn.polyphase_weight(H[[2, 0, 1]], True)
    assert torch.equal(w, ref)
    H.requires_grad_()  # the torch gather orders depths the same way
    assert torch.equal(fn.polyphase_weight(H, True, depth_order=(2, 0, 1)).detach(), ref)
    wb = fn.polyphase_weight(H.detach(), False, depth_order=(2, 0, 1))
    assert torch.equal(fn.polyphase_weight(H, False, depth_order=(2, 0, 1)).detach(), wb)
    assert wb.transpose(2, 3).is_contiguous()


def test_tap_runs_fuse_only_near_equal_prefixes():
    assert correlate.tap_runs([0, 4, 4, 4, 0, 8, 8, 1], 8) == [(1, 4, 4), (5, 7, 8), (7, 8, 1)]
    assert correlate.tap_runs([4, 4, 4, 4], 2) == [(0, 2, 4), (2, 4, 4)]
    assert correlate.tap_runs([0, 0], 3) == []


# ---- strategies --------------------------------------------------------------------------------------
# (B, C_in, C_out, T_y, T_x, A_y, A_x): a 1 × 1 output, an output smaller than the taps, T = 1, B > 1
SHAPES = [(1, 5, 3, 4, 3, 1, 1), (2, 7, 4, 5, 6, 2, 3), (3, 4, 6, 1, 1, 5, 4), (2, 9, 5, 1, 4, 3, 7), (1, 6, 8, 3, 3, 8, 9)]


def _weight(gen, T_y, T_x, C_out, C_in, transposed: bool) -> torch.Tensor:
    if transposed:  # tap matrices stored transposed, as the back weight
        return torch.randn((T_y, T_x, C_in, C_out), generator=gen, dtype=torch.float64).transpose(2, 3)
    return torch.randn((T_y, T_x, C_out, C_in), generator=gen, dtype=torch.float64)


def _random_prefix(gen, T_y, T_x, C_out, C_in) -> fn.TapPrefix:
    rows = torch.randint(0, C_out + 1, (T_y * T_x,), generator=gen).tolist()
    cols = torch.randint(0, C_in + 1, (T_y * T_x,), generator=gen).tolist()
    return fn.TapPrefix((T_y, T_x), tuple(rows), tuple(cols))


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("strategy", ["tap", "im2col", "col2im", "auto", "col2im-torch"])
def test_strategies_equal_conv2d(shape, strategy, gen, monkeypatch):
    B, C_in, C_out, T_y, T_x, A_y, A_x = shape
    if strategy == "col2im-torch":  # the torch shifted sum, where numba does not serve
        monkeypatch.setattr(correlate, "tap_sum_applies", lambda out: False)
        strategy = "col2im"
    w = _weight(gen, T_y, T_x, C_out, C_in, transposed=strategy in ("im2col", "auto"))
    x = torch.randn((B, C_in, A_y + T_y - 1, A_x + T_x - 1), generator=gen, dtype=torch.float64)
    ref = F.conv2d(x, w.permute(2, 3, 0, 1))
    out = fn.polyphase_correlate(x, w, strategy=strategy)
    assert out.shape == ref.shape
    assert torch.allclose(out, ref, rtol=0, atol=1e-13 * float(ref.abs().max()))
    # with a prefix: zero the weight outside it; the skipping path equals conv2d with the zeroed weight
    prefix = _random_prefix(gen, T_y, T_x, C_out, C_in)
    wz = w.clone() if strategy in ("tap", "col2im") else w.transpose(2, 3).clone().transpose(2, 3)
    for t_y in range(T_y):
        for t_x in range(T_x):
            r, c = prefix.at(t_y, t_x)
            wz[t_y, t_x, r:] = 0
            wz[t_y, t_x, :, c:] = 0
    ref = F.conv2d(x, wz.permute(2, 3, 0, 1))
    out = fn.polyphase_correlate(x, wz, prefix, strategy=strategy)
    assert torch.allclose(out, ref, rtol=0, atol=1e-13 * max(1.0, float(ref.abs().max())))


@pytest.mark.parametrize("shape", SHAPES)
def test_adjoint_with_a_prefix_passes_the_dot_test(shape, gen):
    B, C_in, C_out, T_y, T_x, A_y, A_x = shape
    w = _weight(gen, T_y, T_x, C_out, C_in, transposed=False)
    prefix = _random_prefix(gen, T_y, T_x, C_out, C_in)
    for t_y in range(T_y):
        for t_x in range(T_x):
            r, c = prefix.at(t_y, t_x)
            w[t_y, t_x, r:] = 0
            w[t_y, t_x, :, c:] = 0
    x = torch.randn((B, C_in, A_y + T_y - 1, A_x + T_x - 1), generator=gen, dtype=torch.float64)
    y = torch.randn((B, C_out, A_y, A_x), generator=gen, dtype=torch.float64)
    err = dot_test(lambda v: fn.polyphase_correlate(v, w, prefix), lambda u: fn.polyphase_correlate_adjoint(u, w, prefix), x, y)
    assert err < 1e-14
    full = fn.polyphase_correlate_adjoint(y, w)
    assert torch.allclose(fn.polyphase_correlate_adjoint(y, w, prefix), full, rtol=0, atol=1e-13 * float(full.abs().max()))


def test_im2col_needs_the_transposed_layout_and_a_known_strategy(gen):
    w = _weight(gen, 2, 2, 3, 4, transposed=False)
    x = torch.randn((1, 4, 5, 5), generator=gen, dtype=torch.float64)
    with pytest.raises(ValueError, match="stored transposed"):
        fn.polyphase_correlate(x, w, strategy="im2col")
    with pytest.raises(ValueError, match="strategy"):
        fn.polyphase_correlate(x, w, strategy="fast")


def _spy_scratch_and_gemms(monkeypatch, gemm: str) -> tuple[list[int], list[tuple[int, int]]]:
    """Record every scratch allocation (elements) and every GEMM's matrix shape of the im2col/col2im kernels.

    Scratch goes through the public seam :func:`correlate.scratch_buffer`; the GEMMs are
    ``Tensor.addmm_`` (im2col: the ``(M, K)`` columns) or ``torch.mm`` (col2im: the ``(rows, C_in)`` weights).
    """
    scratch: list[int] = []
    gemms: list[tuple[int, int]] = []
    real_scratch = correlate.scratch_buffer
    monkeypatch.setattr(correlate, "scratch_buffer",
                        lambda like, n: scratch.append(int(n)) or real_scratch(like, n))
    if gemm == "addmm_":
        real = torch.Tensor.addmm_
        monkeypatch.setattr(torch.Tensor, "addmm_",
                            lambda self, a, b, **k: gemms.append(tuple(a.shape)) or real(self, a, b, **k))
    else:
        real = torch.mm
        monkeypatch.setattr(torch, "mm", lambda a, b, **k: gemms.append(tuple(a.shape)) or real(a, b, **k))
    return scratch, gemms


@pytest.mark.parametrize("taps_per_gemm", [0, 1, 2, 3])
def test_im2col_scratch_is_bounded(gen, monkeypatch, taps_per_gemm):
    B, C_in, C_out, T_y, T_x, A_y, A_x = 2, 5, 3, 3, 4, 4, 3
    window = B * A_y * A_x * C_in  # one tap's copied input window, 120 elements
    bound = max(1, taps_per_gemm) * window + window // 2 if taps_per_gemm else window // 2  # 0: below one window
    monkeypatch.setattr(correlate, "IM2COL_SCRATCH_ELEMENTS", bound)
    w = _weight(gen, T_y, T_x, C_out, C_in, transposed=True)
    x = torch.randn((B, C_in, A_y + T_y - 1, A_x + T_x - 1), generator=gen, dtype=torch.float64)
    ref = F.conv2d(x, w.permute(2, 3, 0, 1))
    scratch, gemms = _spy_scratch_and_gemms(monkeypatch, "addmm_")
    out = fn.polyphase_correlate(x, w, strategy="im2col")
    assert torch.allclose(out, ref, rtol=0, atol=1e-13 * float(ref.abs().max()))
    # the bound is honoured: one scratch, never above the bound (or one tap's window, the least that works)
    assert len(scratch) == 1 and scratch[0] <= max(bound, window)
    k = max(1, taps_per_gemm)  # taps the bound lets one GEMM take
    assert all(K % C_in == 0 and K // C_in <= k for _, K in gemms), gemms
    assert len(gemms) == T_y * -(-T_x // k)  # each tap row in runs of k taps


@pytest.mark.parametrize("compiled", [True, False])
@pytest.mark.parametrize("taps_per_gemm", [0, 1, 2, 5])
def test_col2im_scratch_is_bounded(gen, monkeypatch, compiled, taps_per_gemm):
    if not compiled:
        monkeypatch.setattr(correlate, "tap_sum_applies", lambda out: False)
    B, C_in, C_out, T_y, T_x, A_y, A_x = 2, 5, 3, 3, 4, 4, 3
    block = C_out * B * (A_y + T_y - 1) * (A_x + T_x - 1)  # one tap's block of the GEMM's result, 216 elements
    bound = taps_per_gemm * block + block // 2 if taps_per_gemm else block // 2
    monkeypatch.setattr(correlate, "IM2COL_SCRATCH_ELEMENTS", bound)
    w = _weight(gen, T_y, T_x, C_out, C_in, transposed=False)
    x = torch.randn((B, C_in, A_y + T_y - 1, A_x + T_x - 1), generator=gen, dtype=torch.float64)
    ref = F.conv2d(x, w.permute(2, 3, 0, 1))
    scratch, gemms = _spy_scratch_and_gemms(monkeypatch, "mm")
    out = fn.polyphase_correlate(x, w, strategy="col2im")
    assert torch.allclose(out, ref, rtol=0, atol=1e-13 * float(ref.abs().max()))
    assert len(scratch) == 1 and scratch[0] <= max(bound, block)
    k = max(1, taps_per_gemm)
    assert all(rows % C_out == 0 and rows // C_out <= k for rows, _ in gemms), gemms
    assert len(gemms) == -(-T_y * T_x // k)  # the flat taps in runs of k


def test_col2im_needs_a_row_major_weight(gen):
    w = _weight(gen, 2, 2, 3, 4, transposed=True)
    x = torch.randn((1, 4, 5, 5), generator=gen, dtype=torch.float64)
    with pytest.raises(ValueError, match="row-major"):
        fn.polyphase_correlate(x, w, strategy="col2im")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("strategy", ["tap", "col2im"])
def test_forward_projection_strategies_match_the_definition(strategy, dtype, gen):
    H = sparse_psf(gen)
    P = LightFieldProjector(H)
    g = torch.rand((2, H.shape[0], 13, 10), generator=gen, dtype=torch.float64)
    ref = forward_project_direct(g[1], H)
    P32 = P.to(dtype)
    out = fn.forward_project(g.to(dtype), P32.weight_forward, P32.period, P32.shape.kernel, plan=P32.plan, strategy=strategy)
    tol = (1e-13 if dtype == torch.float64 else 1e-5) * float(ref.abs().max())
    assert torch.allclose(out[1].double(), ref, rtol=0, atol=tol)


@pytest.mark.parametrize("strategy", ["tap", "im2col"])
def test_back_projection_strategies_match_the_definition(strategy, gen):
    H = sparse_psf(gen)
    P = LightFieldProjector(H)
    f = torch.rand((2, 13, 10), generator=gen, dtype=torch.float64)
    ref = back_project_direct(f[1], transpose_psf(H))
    out = fn.back_project(f, P.weight_back, P.period, P.kernel_t, plan=P.plan, strategy=strategy)
    assert torch.allclose(out[1], ref, rtol=0, atol=1e-13 * float(ref.abs().max()))
    assert torch.allclose(out[1], P.back_project(f[1]), rtol=0, atol=1e-13 * float(ref.abs().max()))


def test_subnormal_entries_count_as_the_zeros_the_projector_makes_them(gen):
    H = sparse_psf(gen, dtype=torch.float32)
    tiny = torch.finfo(torch.float32).tiny
    faint = H.clone()
    faint[3] = 1e-42  # a depth whose every value is subnormal in float32
    assert bool((faint[3] > 0).all())
    assert bool(fn.depth_tap_support(faint)[3].all())  # nonzero: it reaches every tap
    assert not bool(fn.depth_tap_support(faint, flush_below=tiny)[3].any())  # flushed: it reaches none
    clean = faint.clone()
    clean[3] = 0
    # the projector plans a PSF with subnormals as its flushed self, so both run the same GEMMs
    assert LightFieldProjector(faint).plan == LightFieldProjector(clean).plan
