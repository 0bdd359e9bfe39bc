"""The compiled transpose gather (prefetching kernel) against a numpy reference, the torch gather and itself."""
from __future__ import annotations

import contextlib

import numpy as np
import pytest
import torch

from lfdeconv import CompatibilityWarning, transpose_index, transpose_psf
from lfdeconv.transpose import gather as _gather

NUMBA_DTYPES = [np.float32, np.float64, np.int32, np.int64, np.uint16, np.uint8, np.int16]


def reference_gather(src: np.ndarray, out_shape, row_off: np.ndarray, col_off: np.ndarray) -> np.ndarray:
    """``out[n, m, j, i] = src.ravel()[row_off[n, j] + col_off[m, i]]``, zero where either offset is -1."""
    flat = src.reshape(-1)
    r = row_off[:, None, :, None]
    c = col_off[None, :, None, :]
    ok = (r >= 0) & (c >= 0)
    idx = np.where(ok, r + c, 0)
    out = np.where(ok, flat[idx], np.zeros((), src.dtype)).astype(src.dtype)
    assert out.shape == tuple(out_shape)
    return out


def random_tables(rng, in_shape, out_shape, hole_fraction):
    """Arbitrary (not a transpose) row and column offset tables into a depth of ``in_shape``, ``-1`` holes."""
    n_y, n_x, n_t, n_s = in_shape
    o_y, o_x, o_t, o_s = out_shape
    N = rng.integers(0, n_y, (o_y, o_t))
    J = rng.integers(0, n_t, (o_y, o_t))
    M = rng.integers(0, n_x, (o_x, o_s))
    I = rng.integers(0, n_s, (o_x, o_s))
    row = N * (n_x * n_t * n_s) + J * n_s
    col = M * (n_t * n_s) + I
    row[rng.random(row.shape) < hole_fraction] = -1
    col[rng.random(col.shape) < hole_fraction] = -1
    return np.ascontiguousarray(row, np.int64), np.ascontiguousarray(col, np.int64)


@pytest.mark.parametrize(
    "in_shape, out_shape",
    [
        ((3, 5, 7, 9), (3, 5, 7, 9)),
        ((2, 7, 5, 33), (4, 3, 6, 17)),  # fewer output classes than source classes: several rows prefetched per m
        ((4, 2, 3, 5), (2, 9, 4, 40)),  # more output classes than source classes
        ((1, 1, 1, 1), (1, 1, 1, 1)),
        ((1, 3, 2, 70), (2, 1, 3, 3)),  # source rows longer than a cache line, one output class
        ((2, 70, 2, 5), (2, 66, 3, 4)),  # slabs of more than PREFETCH_MAX_ROWS rows: no prefetch by default
    ],
)
@pytest.mark.parametrize("dtype", NUMBA_DTYPES)
def test_kernel_equals_reference_on_arbitrary_tables(in_shape, out_shape, dtype, rng):
    src = (rng.random(in_shape) * 200).astype(dtype)
    for holes in (0.0, 0.3):
        row, col = random_tables(rng, in_shape, out_shape, holes)
        expected = reference_gather(src, out_shape, row, col)
        for prefetch in (None, True, False):
            out = np.full(out_shape, 7, dtype)  # stale values must all be overwritten
            _gather.gather_depth_numba(src, out, row, col, prefetch=prefetch)
            np.testing.assert_array_equal(out, expected)


def test_kernel_rows_that_are_all_holes_are_zero(rng):
    src = rng.random((3, 4, 5, 7)).astype(np.float32)
    row, col = random_tables(rng, src.shape, (3, 4, 5, 7), 0.0)
    row[1, :] = -1
    col[2, :] = -1
    out = np.full(src.shape, np.nan, np.float32)
    _gather.gather_depth_numba(src, out, row, col)
    assert not np.isnan(out).any()
    assert (out[1] == 0).all() and (out[:, 2] == 0).all()
    np.testing.assert_array_equal(out, reference_gather(src, src.shape, row, col))


def test_kernel_rejects_a_depth_that_is_not_4d():
    with pytest.raises(ValueError, match="4-D PSF depth"):
        _gather.gather_depth_numba(np.zeros((3, 5)), np.zeros((1, 1, 1, 1)), np.zeros((1, 1), np.int64), np.zeros((1, 1), np.int64))


@pytest.mark.parametrize(
    "shape, period, mode",
    [
        ((2, 5, 7, 21, 19), None, "exact"),
        ((1, 6, 4, 20, 18), None, "exact"),  # even classes and even kernels (virtual padding: -1 entries)
        ((1, 5, 5, 15, 15), None, "prevedel"),  # zero border: -1 rows and columns
        ((2, 3, 3, 13, 11), (5, 5), "exact"),  # coarser voxel grid: 5 pixel classes from 3 voxel classes
        ((1, 2, 3, 9, 13), (4, 7), "exact"),
    ],
)
@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.int32, np.uint16])
def test_transpose_equals_the_torch_gather(shape, period, mode, dtype, rng):
    """Every path the driver takes (numpy and torch CPU through the kernel) is bit for bit the torch gather."""
    H = (rng.random(shape) * 1000).astype(dtype)
    index = transpose_index(shape, mode, lenslet_period=period)
    tables = [torch.as_tensor(t) for t in (index.class_y, index.kernel_y, index.class_x, index.kernel_x)]
    expected = torch.stack([_gather.gather_depth_torch(torch.from_numpy(H[z]), *tables) for z in range(shape[0])]).numpy()
    kwargs = {"lenslet_period": period} if period is not None else {}
    def warns():
        return pytest.warns(CompatibilityWarning) if mode == "prevedel" else contextlib.nullcontext()

    with warns():
        got_np = transpose_psf(H, mode, **kwargs)
    with warns():
        got_t = transpose_psf(torch.from_numpy(H), mode, **kwargs)
    np.testing.assert_array_equal(got_np, expected)
    np.testing.assert_array_equal(got_t.numpy(), expected)


def test_large_transpose_is_exact(gen):
    """A transpose of 39 MB (slabs of 11 rows of 181, prefetched) is the exact gather, and an involution."""
    H = torch.rand((3, 9, 11, 181, 181), generator=gen)  # 3 depths of 13 MB: a 39 MB output
    Ht = transpose_psf(H)
    index = transpose_index(H.shape)
    tables = [torch.as_tensor(t) for t in (index.class_y, index.kernel_y, index.class_x, index.kernel_x)]
    for z in range(H.shape[0]):
        assert torch.equal(Ht[z], _gather.gather_depth_torch(H[z], *tables))
    assert torch.equal(transpose_psf(Ht), H)
