"""The checks and dtype policy for measured images (reconstruct/data.py), shared by RL and the gradient method."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from lfdeconv import LightFieldProjector
from lfdeconv.reconstruct import GradientReconstruction, RichardsonLucy, prepare_image

from tests.conftest import random_psf

SHAPES = [(1, 1), (5, 7), (2, 3, 4), (1, 6, 1)]


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("dtype,compute", [
    (np.uint8, torch.float32), (np.uint16, torch.float32), (np.int32, torch.float32), (np.int64, torch.float32),
    (np.bool_, torch.float32), (np.float16, torch.float32), (np.float32, torch.float32), (np.float64, torch.float64),
])
def test_dtype_policy_on_several_shapes(shape, dtype, compute, rng):
    data = rng.integers(0, 2 if dtype is np.bool_ else 200, size=shape).astype(dtype)
    for image, name in ((data, str(data.dtype)), (torch.from_numpy(data), str(torch.from_numpy(data).dtype)[6:])):
        prepared = prepare_image(image)
        assert prepared.compute_dtype == compute and prepared.image.dtype == compute
        assert prepared.input_dtype == name
        assert prepared.image.shape == shape
        assert torch.equal(prepared.image.double(), torch.from_numpy(data.astype(np.float64)))


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("dtype", [np.complex64, np.complex128])
def test_complex_images_are_refused_on_several_shapes(shape, dtype, rng):
    data = (rng.random(shape) + 1j * (0.5 + rng.random(shape))).astype(dtype)
    assert np.all(data.imag != 0)
    for image in (data, torch.from_numpy(data)):
        with pytest.raises(TypeError, match="expected real numbers"):
            prepare_image(image)


@pytest.mark.parametrize("dtype", [np.int64, np.uint32, np.int32])
def test_integer_counts_reach_a_float64_projector_exactly(dtype, gen):
    """2²⁴ + 1 has no float32 representation; a float64 computation must see it unchanged."""
    counts = np.full((6, 6), 2**24 + 1, dtype=dtype)
    counts[0, 0] = 2**31 - 1 if dtype != np.uint32 else 2**32 - 1
    exact = torch.from_numpy(counts.astype(np.float64))
    assert torch.equal(prepare_image(counts, dtype=torch.float64).image, exact)
    assert torch.equal(prepare_image(torch.from_numpy(counts), dtype=torch.float64).image, exact)
    P = LightFieldProjector(random_psf((1, 3, 3, 3, 3), gen))
    assert torch.equal(GradientReconstruction(P, counts).data[0], exact)
    # without a dtype, integer counts are computed in float32 (the policy), rounded once
    assert torch.equal(prepare_image(counts).image, exact.float())


def test_big_endian_arrays_are_read_in_native_order():
    native = np.arange(12, dtype=np.float64).reshape(3, 4)
    for dtype in (">f8", ">f4", ">u2", ">i4"):
        swapped = native.astype(dtype)
        assert torch.equal(prepare_image(swapped, dtype=torch.float64).image, torch.from_numpy(native))


def test_finite_values_beyond_float32_say_so(gen):
    image = np.full((5, 5), 1e300)
    with pytest.raises(ValueError, match=r"reach 1e\+300, beyond the range of float32.*finite.*float64") as err:
        prepare_image(image, dtype=torch.float32)
    assert "NaN" not in str(err.value)
    P32 = LightFieldProjector(random_psf((1, 3, 3, 3, 3), gen, torch.float32))
    with pytest.raises(ValueError, match="beyond the range of float32"):
        RichardsonLucy(P32, max_iter=1)(image)
    # the same data in a float64 computation are reconstructed
    vol = RichardsonLucy(P32.to(torch.float64), max_iter=5)(image)
    assert bool(torch.isfinite(vol).all()) and float(vol.max()) > 1e299


def test_values_below_the_float32_range_say_so():
    with pytest.raises(ValueError, match=r"at most 1e-300, below the normal range of float32"):
        prepare_image(np.full((4, 4), 1e-300), dtype=torch.float32)
    assert float(prepare_image(np.full((4, 4), 1e-300)).image.max()) == 1e-300  # kept in float64


def test_nan_and_inf_are_named_before_any_conversion():
    for bad in (float("nan"), float("inf")):
        image = np.ones((4, 4))
        image[1, 2] = bad
        with pytest.raises(ValueError, match="holds 1 NaN or Inf"):
            prepare_image(image, dtype=torch.float32)
