"""The transpose ``Ht`` by index mapping: against the direct definition, the paper's literal loops, and itself."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

import lfdeconv
from lfdeconv import CompatibilityWarning, transpose_index, transpose_psf, transpose_psf_by_depth

# (n_z, n_y, n_x, n_t, n_s): odd/even classes and kernels, n_s < n_x, non-square, single class, single tap
SHAPES = [
    (1, 1, 1, 1, 1),
    (1, 3, 3, 7, 7),
    (2, 3, 5, 9, 7),
    (1, 5, 3, 5, 11),
    (3, 4, 4, 9, 9),  # even classes
    (1, 2, 6, 5, 3),  # n_s < n_x, even classes, n_x != n_y
    (2, 7, 2, 3, 13),
    (1, 1, 5, 1, 9),
    (2, 3, 3, 6, 8),  # even kernels -> padded
    (1, 4, 3, 4, 5),  # one even kernel size
    (1, 6, 6, 2, 2),  # kernel smaller than the period, even
]


def direct_transpose(H: np.ndarray) -> np.ndarray:
    """docs/theory.md#the-index-mapping-h-ht evaluated element by element, with the high-end zero padding of even kernels spelled out."""
    n_z, n_y, n_x, n_t, n_s = H.shape
    Hp = np.pad(H, ((0, 0), (0, 0), (0, 0), (0, 1 - n_t % 2), (0, 1 - n_s % 2)))
    n_t, n_s = Hp.shape[3:]
    c_t, c_s = n_t // 2, n_s // 2
    Ht = np.zeros_like(Hp)
    for z in range(n_z):
        for n in range(n_y):
            for m in range(n_x):
                for j in range(n_t):
                    for i in range(n_s):
                        Ht[z, n, m, j, i] = Hp[z, (n + j - c_t) % n_y, (m + i - c_s) % n_x, n_t - 1 - j, n_s - 1 - i]
    return Ht


def paper_literal(H: np.ndarray) -> np.ndarray:
    """The paper's eqs. (4)–(9) and Fig. 9 transcribed literally: 1-based loops over m, i, n, j.

    Paper order ``H(s, t, x, y, z)`` is our ``H[z, y, x, t, s]``; ``Ht(i', j', m', n', :) = H(i, j, M, N, :)``.
    """
    n_z, n_y, n_x, n_t, n_s = H.shape
    Ht = np.zeros_like(H)
    shift_x, shift_y = (n_s - n_x) // 2, (n_t - n_y) // 2
    for m in range(1, n_x + (n_s - n_x) + 1):
        alpha = m - shift_x  # eq. (4)
        if alpha > n_x:  # eq. (5)
            M = alpha - int(np.floor((alpha - 1) / n_x)) * n_x
        elif alpha <= 0:
            M = alpha + int(np.ceil((1 - alpha) / n_x)) * n_x  # the ceiling the second case needs
        else:
            M = alpha
        for i in range(1, n_s + 1):
            i_p = n_s - i + (n_s % 2)  # eq. (8)
            m_p = i - n_x + alpha + (n_x - 1) // 2 - shift_x  # eq. (6)
            if not (i_p > 0 and 0 < m_p <= n_x):
                continue
            for n in range(1, n_y + (n_t - n_y) + 1):
                beta = n - shift_y
                if beta > n_y:
                    N = beta - int(np.floor((beta - 1) / n_y)) * n_y
                elif beta <= 0:
                    N = beta + int(np.ceil((1 - beta) / n_y)) * n_y
                else:
                    N = beta
                for j in range(1, n_t + 1):
                    j_p = n_t - j + (n_t % 2)  # eq. (9)
                    n_p = j - n_y + beta + (n_y - 1) // 2 - shift_y  # eq. (7)
                    if j_p > 0 and 0 < n_p <= n_y:
                        Ht[:, n_p - 1, m_p - 1, j_p - 1, i_p - 1] = H[:, N - 1, M - 1, j - 1, i - 1]
    return Ht


@pytest.mark.parametrize("shape", SHAPES)
def test_matches_direct_definition(shape, rng):
    H = rng.random(shape)
    Ht = transpose_psf(H)
    assert isinstance(Ht, np.ndarray) and Ht.dtype == H.dtype
    assert Ht.shape == (shape[0], shape[1], shape[2], shape[3] | 1, shape[4] | 1)
    np.testing.assert_array_equal(Ht, direct_transpose(H))


@pytest.mark.parametrize("shape", SHAPES)
def test_torch_paths_agree_with_numpy(shape, rng):
    H = rng.random(shape)
    expected = direct_transpose(H)
    t = torch.from_numpy(H)
    fast = transpose_psf(t)
    assert isinstance(fast, torch.Tensor) and fast.dtype == torch.float64
    np.testing.assert_array_equal(fast.numpy(), expected)
    # The differentiable torch path (used for PSFs that require grad and for other devices)
    slow = transpose_psf(t.clone().requires_grad_(True))
    np.testing.assert_array_equal(slow.detach().numpy(), expected)


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.int32, np.uint16, np.complex64])
def test_any_dtype_is_rearranged_exactly(dtype, rng):
    H = (rng.random((2, 3, 4, 5, 7)) * 1000).astype(dtype)
    np.testing.assert_array_equal(transpose_psf(H), direct_transpose(H))


def test_bfloat16_and_half_tensors(gen):
    H = torch.rand((2, 3, 4, 5, 5), generator=gen)
    for dtype in (torch.bfloat16, torch.float16):
        Hd = H.to(dtype)
        Ht = transpose_psf(Hd)
        assert Ht.dtype == dtype
        assert torch.equal(Ht.float(), torch.from_numpy(direct_transpose(Hd.float().numpy())))


@pytest.mark.parametrize("shape", [s for s in SHAPES if s[3] % 2 and s[4] % 2])
def test_involution_bit_for_bit(shape, rng):
    H = rng.standard_normal(shape).astype(np.float32)
    back = transpose_psf(transpose_psf(H))
    assert back.tobytes() == H.tobytes()


def test_even_kernel_involution_returns_padded_psf(rng):
    H = rng.random((2, 3, 3, 6, 8))
    back = transpose_psf(transpose_psf(H))
    assert back.shape == (2, 3, 3, 7, 9)
    np.testing.assert_array_equal(back, lfdeconv.pad_kernel_to_odd(H))


@pytest.mark.parametrize("shape", [(1, 3, 3, 7, 7), (2, 3, 5, 9, 7), (1, 5, 3, 5, 11), (1, 3, 3, 3, 3), (1, 5, 5, 3, 3), (1, 3, 7, 5, 15)])
def test_paper_literal_loops_with_padding_give_exact_form(shape, rng):
    """The paper's remedy: pad each kernel slice by (n−1)/2 zeros on each side, transpose literally, crop the centre."""
    H = rng.random(shape)
    n_y, n_x = shape[1:3]
    py, px = (n_y - 1) // 2, (n_x - 1) // 2
    padded = np.pad(H, ((0, 0), (0, 0), (0, 0), (py, py), (px, px)))
    literal = paper_literal(padded)[:, :, :, py : py + shape[3], px : px + shape[4]]
    np.testing.assert_array_equal(literal, transpose_psf(H))


@pytest.mark.parametrize("shape", [(1, 3, 3, 7, 7), (2, 3, 5, 9, 7), (1, 5, 3, 5, 11), (1, 3, 3, 3, 3), (1, 4, 6, 8, 10)])
def test_prevedel_mode_is_the_unpadded_literal_loops(shape, rng):
    H = rng.random(shape)
    with pytest.warns(CompatibilityWarning, match="drops"):
        compat = transpose_psf(H, transpose_mode="prevedel")
    assert compat.shape == H.shape
    np.testing.assert_array_equal(compat, paper_literal(H))


def test_prevedel_mode_differs_and_reports_dropped_mass(rng):
    """On a 45 × 45 kernel with 15 × 15 classes, 16 % of the compatibility Ht is zero where the exact one is not."""
    H = rng.random((1, 15, 15, 45, 45)) + 0.1  # strictly positive: every exact entry is nonzero
    with pytest.warns(CompatibilityWarning) as record:
        compat = transpose_psf(H, transpose_mode="prevedel")
    exact = transpose_psf(H)
    zero_fraction = float(np.mean((compat == 0) & (exact != 0)))
    assert 0.15 < zero_fraction < 0.17
    # where the compatibility mode has a value it is the exact value
    nz = compat != 0
    np.testing.assert_array_equal(compat[nz], exact[nz])
    # reported mass loss equals the mass missing from its Ht (the map is injective)
    dropped = lfdeconv.prevedel_dropped_mass(H)
    assert dropped == pytest.approx(1 - compat.sum() / H.sum(), rel=1e-12)
    assert f"{100 * dropped:.3g}%" in str(record[0].message)
    assert record[0].message.dropped_fraction == dropped
    assert lfdeconv.prevedel_dropped_mass(np.zeros((1, 3, 3, 3, 3))) == 0.0


def test_index_is_two_small_tables():
    index = transpose_index((11, 95, 55, 181, 181))
    assert index.class_y.shape == index.kernel_y.shape == (95, 181)
    assert index.class_x.shape == index.kernel_x.shape == (55, 181)
    row_off, col_off = index.offsets()
    assert row_off.shape == (95, 181) and col_off.shape == (55, 181)
    # each table is a bijection onto its source pairs
    rows, cols = index.source_mask()
    assert rows.all() and cols.all()
    assert len(set(zip(index.class_y.ravel(), index.kernel_y.ravel()))) == 95 * 181


def test_out_and_by_depth_streaming_to_disk(tmp_path, rng):
    H = rng.random((3, 3, 4, 7, 6)).astype(np.float32)
    expected = direct_transpose(H)
    np.save(tmp_path / "H.npy", H)
    H_mm = np.load(tmp_path / "H.npy", mmap_mode="r")
    out = np.lib.format.open_memmap(tmp_path / "Ht.npy", mode="w+", dtype=np.float32, shape=expected.shape)
    for z, Ht_z in transpose_psf_by_depth(H_mm):
        out[z] = Ht_z
    out.flush()
    np.testing.assert_array_equal(np.load(tmp_path / "Ht.npy"), expected)
    # out= on a memmap and on a tensor
    out2 = np.lib.format.open_memmap(tmp_path / "Ht2.npy", mode="w+", dtype=np.float32, shape=expected.shape)
    assert transpose_psf(H_mm, out=out2) is out2
    np.testing.assert_array_equal(out2, expected)
    t_out = torch.empty(expected.shape)
    assert transpose_psf(torch.from_numpy(H), out=t_out) is t_out
    np.testing.assert_array_equal(t_out.numpy(), expected)
    # a Parameter (a tensor subclass) writes into a plain tensor
    p_out = torch.empty(expected.shape)
    assert transpose_psf(torch.nn.Parameter(torch.from_numpy(H), requires_grad=False), out=p_out) is p_out
    np.testing.assert_array_equal(p_out.numpy(), expected)
    # the input is never modified
    np.testing.assert_array_equal(np.load(tmp_path / "H.npy"), H)


def test_bad_input_errors():
    with pytest.raises(ValueError, match="must be 5-D"):
        transpose_psf(np.zeros((3, 3, 5, 5)))
    with pytest.raises(ValueError, match="empty axis"):
        transpose_psf(np.zeros((1, 0, 3, 5, 5)))
    with pytest.raises(ValueError, match="mode must be one of"):
        transpose_psf(np.zeros((1, 3, 3, 5, 5)), transpose_mode="fast")
    with pytest.raises(ValueError, match=r"out has shape .* needs \(1, 3, 3, 5, 5\)"):
        transpose_psf(np.zeros((1, 3, 3, 4, 5)), out=np.zeros((1, 3, 3, 4, 5)))
    with pytest.raises(TypeError, match="must be a torch.Tensor or numpy.ndarray"):
        transpose_psf([[1.0]])
    with pytest.raises(TypeError, match="same kind"):
        transpose_psf(torch.zeros((1, 3, 3, 5, 5)), out=np.zeros((1, 3, 3, 5, 5)))


def test_no_warning_in_exact_mode(rng):
    H = rng.random((1, 3, 3, 5, 5))
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        Ht = transpose_psf(H)
        depths = dict(transpose_psf_by_depth(H))
    assert record == []
    np.testing.assert_array_equal(Ht, direct_transpose(H))  # and it is the definition
    np.testing.assert_array_equal(np.stack([depths[z] for z in sorted(depths)]), Ht)
    # the same calls in the compatibility mode do warn (so the record above could have caught one)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        transpose_psf(H, transpose_mode="prevedel")
        transpose_psf_by_depth(H, transpose_mode="prevedel")
    assert [type(w.message) for w in record] == [CompatibilityWarning, CompatibilityWarning]


def test_mode_keyword_is_a_deprecated_alias_of_transpose_mode(rng):
    H = rng.random((2, 3, 3, 5, 5))
    with pytest.warns(DeprecationWarning, match="transpose_mode"), pytest.warns(CompatibilityWarning):
        old = transpose_psf(H, mode="prevedel")
    with pytest.warns(CompatibilityWarning):
        np.testing.assert_array_equal(old, transpose_psf(H, transpose_mode="prevedel"))
    with pytest.warns(DeprecationWarning, match="transpose_mode"):
        assert transpose_index(H.shape, mode="exact").out_shape == transpose_index(H.shape).out_shape
    with pytest.warns(DeprecationWarning, match="transpose_mode"):
        depths = dict(transpose_psf_by_depth(H, mode="exact"))
    np.testing.assert_array_equal(depths[1], transpose_psf(H)[1])
    np.testing.assert_array_equal(transpose_psf(H, "exact"), direct_transpose(H))  # positional, as before


def test_non_contiguous_inputs_and_outputs(rng):
    H = rng.random((2, 3, 4, 5, 7))
    expected = direct_transpose(H)
    np.testing.assert_array_equal(transpose_psf(np.asfortranarray(H)), expected)
    strided = torch.from_numpy(np.ascontiguousarray(H.transpose(4, 1, 2, 3, 0))).permute(4, 1, 2, 3, 0)
    assert not strided.is_contiguous()
    np.testing.assert_array_equal(transpose_psf(strided).numpy(), expected)
    out = np.asfortranarray(np.zeros_like(H))
    transpose_psf(H, out=out)
    np.testing.assert_array_equal(out, expected)


def test_by_depth_checks_its_arguments_at_once():
    with pytest.raises(ValueError, match="mode must be one of"):
        transpose_psf_by_depth(np.zeros((1, 3, 3, 5, 5)), transpose_mode="fast")  # no iteration needed


@pytest.mark.parametrize("shape", [(1, 3, 3, 5, 5), (2, 3, 4, 6, 7)])
def test_conjugate_and_negative_views_are_transposed(shape, gen):
    """A conjugate view (``H.conj()``) and a negative view have no numpy form; they are read like any tensor."""
    H = torch.complex(torch.rand(shape, generator=gen), torch.rand(shape, generator=gen))
    expected = transpose_psf(H)
    view = H.conj()
    assert view.is_conj()
    assert torch.equal(transpose_psf(view), expected.conj())
    neg = torch._neg_view(torch.rand(shape, generator=gen, dtype=torch.float64))
    assert neg.is_neg()
    assert torch.equal(transpose_psf(neg), transpose_psf(neg.resolve_neg()))
    out = torch.empty_like(expected)
    assert transpose_psf(view, out=out) is out and torch.equal(out, expected.conj())


def test_out_must_match_dtype_and_device(rng):
    """``out`` of another dtype would silently convert (float32 H into float64 out); it is refused."""
    H = rng.random((1, 3, 3, 5, 5)).astype(np.float32)
    with pytest.raises(TypeError, match="out has dtype float64 but H is float32"):
        transpose_psf(H, out=np.zeros((1, 3, 3, 5, 5)))
    with pytest.raises(TypeError, match="out has dtype torch.float64 but H is torch.float32"):
        transpose_psf(torch.from_numpy(H), out=torch.zeros((1, 3, 3, 5, 5), dtype=torch.float64))
    with pytest.raises(ValueError, match="out is on meta but H is on cpu"):
        transpose_psf(torch.from_numpy(H), out=torch.empty((1, 3, 3, 5, 5), device="meta"))
    with pytest.raises(ValueError, match="conjugate or negative view"):
        Hc = torch.from_numpy(H).to(torch.complex64)
        transpose_psf(Hc, out=torch.empty_like(Hc).conj())


def test_the_compiled_transpose_keeps_torchs_thread_count(rng):
    """numba's OpenMP layer shares the runtime with torch; a transpose must not change torch's thread count."""
    before = torch.get_num_threads()
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            transpose_psf(rng.random((2, 3, 3, 5, 5)))
            transpose_psf(torch.rand((1, 3, 3, 5, 5)))
            assert torch.get_num_threads() == threads
    finally:
        torch.set_num_threads(before)


def test_out_may_not_share_memory_with_h():
    H = np.random.default_rng(0).random((2, 3, 3, 5, 5))
    with pytest.raises(ValueError, match="shares memory with H"):
        transpose_psf(H, out=H)
    Ht = torch.from_numpy(H.copy())
    with pytest.raises(ValueError, match="shares memory with H"):
        transpose_psf(Ht, out=Ht)
    big = torch.zeros(2, *H.shape, dtype=torch.float64)
    big[0] = torch.from_numpy(H)
    transpose_psf(big[0], out=big[1])  # two halves of one buffer do not overlap: allowed
    torch.testing.assert_close(big[1], torch.from_numpy(transpose_psf(H)), rtol=0, atol=0)
    with pytest.raises(ValueError, match="shares memory with H"):  # an overlapping view is not
        transpose_psf(big.view(-1)[1:H.size + 1].view(H.shape), out=big[0])
    out = np.empty_like(H)
    np.testing.assert_array_equal(transpose_psf(H, out=out), transpose_psf(H))
