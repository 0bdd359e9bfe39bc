"""Compiled cubic Hermite interpolation of a radial table: the NIP field's hot loop, in one pass.

:func:`lfdeconv.simulate.debye.hermite_interpolate` evaluates, per radius ``ρ`` and table row,
``h00(t)·T[k] + h10(t)·D[k] + h01(t)·T[k+1] + h11(t)·D[k+1]`` with ``k = ⌊ρ/step⌋`` (clamped to
the table) and ``t = ρ/step − k``. In torch that is some twenty passes over the grid and four
complex gathers; :func:`hermite_grid` does it in one compiled loop with the same operations in the
same order and precision (real and imaginary parts separately, as torch multiplies a real tensor
into a complex one), so its result is the torch formula's bit for bit (tested on both dtypes).
It is used where nothing needs a gradient, on the CPU, for float32 / float64 (with numba).
"""
from __future__ import annotations

import numpy as np
import torch

try:  # numba is a declared dependency; the torch formula keeps everything working without it.
    import numba
except ImportError:  # pragma: no cover - exercised only without numba
    numba = None

__all__ = ["HAVE_NUMBA", "hermite_grid", "hermite_grid_supports"]

HAVE_NUMBA = numba is not None


def _make_kernel(real: type):  # pragma: no cover - compiled
    """The loop for one real numpy type (its constants and the index conversion stay in that type)."""
    cast = real

    @numba.njit(parallel=True, cache=True, boundscheck=False, nogil=True)
    def kernel(radii, table, derivative, step, out):
        n_z, n_r = table.shape[0], table.shape[1]
        two, three, minus_two, one = cast(2.0), cast(3.0), cast(-2.0), cast(1.0)
        for m in numba.prange(radii.shape[0]):
            u = radii[m] / step
            k = int(np.floor(u))
            if k < 0:
                k = 0
            if k > n_r - 2:
                k = n_r - 2
            t = u - cast(k)
            t2 = t * t
            t3 = t2 * t
            h00 = (two * t3 - three * t2) + one
            h10 = ((t3 - two * t2) + t) * step
            h01 = minus_two * t3 + three * t2
            h11 = (t3 - t2) * step
            for z in range(n_z):
                for part in range(2):
                    out[z, m, part] = (((h00 * table[z, k, part] + h10 * derivative[z, k, part])
                                        + h01 * table[z, k + 1, part]) + h11 * derivative[z, k + 1, part])

    return kernel


_KERNELS = {np.float32: _make_kernel(np.float32), np.float64: _make_kernel(np.float64)} if HAVE_NUMBA else {}
_COMPLEX = {torch.float32: torch.complex64, torch.float64: torch.complex128}


def hermite_grid_supports(table: torch.Tensor, derivative: torch.Tensor, radii_um: torch.Tensor) -> bool:
    """Whether :func:`hermite_grid` applies: numba present, CPU tensors, no gradient wanted, a complex
    table of the radii's precision (float32 or float64)."""
    tensors = (table, derivative, radii_um)
    return (HAVE_NUMBA and radii_um.dtype in _COMPLEX and table.dtype == derivative.dtype == _COMPLEX[radii_um.dtype]
            and all(t.device.type == "cpu" and not t.requires_grad for t in tensors)
            and table.dim() == 2 and derivative.shape == table.shape and table.shape[-1] >= 2)


def hermite_grid(table: torch.Tensor, derivative: torch.Tensor, step_um: float, radii_um: torch.Tensor) -> torch.Tensor:
    """The cubic Hermite interpolation of :func:`lfdeconv.simulate.debye.hermite_interpolate`, compiled.

    ``table``, ``derivative``: (n_z, n_r) complex, values and ``d/dρ`` at ``ρ_k = k·step_um``;
    ``radii_um``: (...) real of the table's precision (see :func:`hermite_grid_supports`).
    Returns (n_z, ...) complex, equal bit for bit to the torch formula. Runs on torch's thread count.
    """
    real = radii_um.dtype
    n_z = table.shape[0]
    flat = radii_um.detach().contiguous().reshape(-1).numpy()
    out = torch.empty((n_z, flat.shape[0]), dtype=table.dtype)
    kernel = _KERNELS[np.float32 if real == torch.float32 else np.float64]
    threads = torch.get_num_threads()
    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
    try:
        kernel(flat, torch.view_as_real(table.detach().contiguous()).numpy(),
               torch.view_as_real(derivative.detach().contiguous()).numpy(),
               flat.dtype.type(step_um), torch.view_as_real(out).numpy())
    finally:
        if torch.get_num_threads() != threads:  # numba's OpenMP layer may have changed torch's count
            torch.set_num_threads(threads)
    return out.reshape(n_z, *radii_um.shape)
