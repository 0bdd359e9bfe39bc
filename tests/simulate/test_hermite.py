"""The NIP field's fast paths give the torch formula's result bit for bit: the compiled Hermite
interpolation (lfdeconv.simulate.hermite) and the reuse of the table's Bessel matrices."""
from __future__ import annotations

import pytest
import torch

from lfdeconv.simulate import debye
from lfdeconv.simulate.debye import bessel_matrices, debye_radial_field, hermite_interpolate, native_image_field
from lfdeconv.simulate.hermite import HAVE_NUMBA, hermite_grid_supports

needs_numba = pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed")
OPTICS = dict(na=0.5, magnification=20.0, wavelength_um=0.525, immersion_index=1.33)


def _torch_formula(table, derivative, step, radii, monkeypatch):
    with monkeypatch.context() as m:
        m.setattr(debye, "COMPILED_HERMITE", False)
        return hermite_interpolate(table, derivative, step, radii)


def _random_table(n_z, n_r, dtype, gen):
    parts = [torch.randn(n_z, n_r, dtype=dtype, generator=gen) for _ in range(4)]
    return torch.complex(parts[0], parts[1]), torch.complex(parts[2], parts[3])


@needs_numba
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape", [(301, 257), (7, 3), (5,), (0,), (1, 1)])
@pytest.mark.parametrize("n_z", [1, 3])
def test_compiled_interpolation_is_the_torch_formula_bit_for_bit(dtype, shape, n_z, gen, monkeypatch):
    table, derivative = _random_table(n_z, 40, dtype, gen)
    step = 0.37
    # radii from 0 to beyond the table's end (the last interval is extrapolated, as in torch)
    radii = torch.rand(shape, dtype=dtype, generator=gen) * step * 43
    if radii.numel():
        radii.view(-1)[0] = 0.0
    assert hermite_grid_supports(table, derivative, radii)
    fast = hermite_interpolate(table, derivative, step, radii)
    slow = _torch_formula(table, derivative, step, radii, monkeypatch)
    assert fast.shape == slow.shape == (n_z, *shape) and fast.dtype == slow.dtype
    assert torch.equal(fast, slow)


@needs_numba
def test_compiled_interpolation_takes_strided_inputs_and_keeps_the_thread_count(gen, monkeypatch):
    table, derivative = _random_table(2, 64, torch.float64, gen)
    radii = (torch.rand(40, 30, dtype=torch.float64, generator=gen) * 20.0).t()  # not contiguous
    threads = torch.get_num_threads()
    fast = hermite_interpolate(table[:, ::2], derivative[:, ::2], 0.6, radii)
    assert torch.get_num_threads() == threads
    assert torch.equal(fast, _torch_formula(table[:, ::2], derivative[:, ::2], 0.6, radii, monkeypatch))


def test_gradients_take_the_torch_formula(gen):
    table, derivative = _random_table(1, 30, torch.float64, gen)
    radii = (torch.rand(6, dtype=torch.float64, generator=gen) * 10.0).requires_grad_(True)
    assert not hermite_grid_supports(table, derivative, radii)
    assert not hermite_grid_supports(table.to(torch.complex64), derivative.to(torch.complex64), radii.detach())
    torch.autograd.gradcheck(lambda r: hermite_interpolate(table, derivative, 0.4, r).abs(), (radii,))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_reused_bessel_matrices_give_the_same_tables_in_any_order(dtype):
    """Tables of different lengths (the NIP fields of one simulation) from one cache equal the
    tables computed alone, bit for bit, whether the longer or the shorter comes first."""
    depths = torch.tensor([-3.0, 4.0], dtype=dtype)
    step = 0.41
    lengths = [1363, 1371, 1400, 90, 1371]
    alone = {n: debye_radial_field(torch.arange(n, dtype=dtype) * step, depths, n_nodes=96, with_derivative=True,
                                   **OPTICS) for n in set(lengths)}
    for order in (lengths, lengths[::-1]):
        cache: dict = {}
        for n in order:
            field, derivative = debye_radial_field(torch.arange(n, dtype=dtype) * step, depths, n_nodes=96,
                                                   with_derivative=True, bessel_cache=cache, **OPTICS)
            assert torch.equal(field, alone[n][0]) and torch.equal(derivative, alone[n][1])
        assert len(cache) == 1 and next(iter(cache.values()))[0].shape[0] == 1400


def test_the_cache_serves_prefixes_extends_longer_grids_and_recomputes_the_rest():
    s, _ = debye.gauss_legendre_unit(64, dtype=torch.float64)
    beta = torch.tensor(1.7, dtype=torch.float64)

    def alone(radii):
        return debye.bessel_j0(beta * radii[:, None] * s[None, :])

    cache: dict = {}
    grid = torch.arange(200, dtype=torch.float64) * 0.5
    j0, _ = bessel_matrices(grid[:120], s, beta, True, cache)
    longer, j1s = bessel_matrices(grid, s, beta, True, cache)       # 80 new rows appended
    assert torch.equal(longer, alone(grid)) and torch.equal(j1s[:120], bessel_matrices(grid[:120], s, beta, True)[1])
    hit, _ = bessel_matrices(grid[:50], s, beta, True, cache)
    assert hit.data_ptr() == longer.data_ptr() and hit.shape == (50, 64)  # a row prefix of the stored matrix
    bent = grid[:50].clone()
    bent[10:] += 0.1                                               # starts alike, not a prefix: afresh
    fresh, _ = bessel_matrices(bent, s, beta, True, cache)
    assert fresh.data_ptr() != longer.data_ptr() and torch.equal(fresh, alone(bent)) and len(cache) == 1
    other = torch.arange(50, dtype=torch.float64) * 0.25           # another spacing: its own entry
    assert torch.equal(bessel_matrices(other, s, beta, True, cache)[0], alone(other)) and len(cache) == 2
    wanting_grad = torch.tensor(1.7, dtype=torch.float64, requires_grad=True)
    j0_grad, _ = bessel_matrices(grid, s, wanting_grad, True, cache)
    assert j0_grad.requires_grad and len(cache) == 2               # neither served from the cache nor stored


@pytest.mark.parametrize("offset", [(0.0, 0.0), (-1 / 6, 1 / 6), (0.0, 0.5)])
def test_nip_field_with_the_fast_paths_is_the_field_without_them(offset, monkeypatch):
    q, half, hi = 5, 30, 3
    i = torch.arange((2 * half + 1) * q + 2 * hi, dtype=torch.float32)
    y = ((i - hi + 0.5) / q - half - 0.5) * 6.5
    grids = (y - offset[0] * 6.5, y - offset[1] * 6.5)
    z = torch.tensor([2.5])
    cache: dict = {}
    native_image_field(*[g[:-7] for g in grids], z, **OPTICS, bessel_cache=cache)  # fills the cache
    fast = native_image_field(*grids, z, **OPTICS, bessel_cache=cache)
    with monkeypatch.context() as m:
        m.setattr(debye, "COMPILED_HERMITE", False)
        slow = native_image_field(*grids, z, **OPTICS)
    assert torch.equal(fast, slow)
