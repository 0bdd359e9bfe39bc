"""Pure kernel of the forward projector's col2im form: the shifted sum of per-tap blocks.

``out[c, b, p_y, p_x] += Σ_t Z[t, c, b, p_y + t_y − off_y, p_x + t_x − off_x]`` for a run of
flat taps ``t = t0 … t0 + n − 1`` (``t_y, t_x = divmod(t, T_x)``), only for output channels
``c < rows[t]`` and only where the input position lies inside ``Z``. ``Z`` is
``(n, C_out, B, A_y, A_x)``, ``out`` ``(C_out, B, O_y, O_x)``; both C-contiguous numpy arrays of
one dtype. Parallel over ``(c, b)``; each output slab stays in cache while every tap adds to it,
in a fixed order (the result does not depend on the thread count).

:func:`tap_sum_numba` is the compiled loop; :func:`lfdeconv.projector.correlate.correlate_col2im` falls back to one slice
addition per tap in torch where numba or the dtype is missing, or the tensors are not on the CPU.
"""
from __future__ import annotations

import numpy as np

from lfdeconv.transpose.gather import HAVE_NUMBA

if HAVE_NUMBA:
    import numba

    @numba.njit(parallel=True, cache=True, boundscheck=False, nogil=True)
    def _tap_sum_kernel(Z, out, rows, t0, T_x, off_y, off_x):  # pragma: no cover - compiled
        n, C_out, B, A_y, A_x = Z.shape
        O_y, O_x = out.shape[2], out.shape[3]
        for q in numba.prange(C_out * B):
            c = q // B
            b = q - c * B
            for i in range(n):
                if c >= rows[t0 + i]:
                    continue
                t = t0 + i
                t_y = t // T_x
                t_x = t - t_y * T_x
                ay0 = max(0, t_y - off_y)
                ay1 = min(A_y, O_y + t_y - off_y)
                ax0 = max(0, t_x - off_x)
                ax1 = min(A_x, O_x + t_x - off_x)
                dx = off_x - t_x
                for a_y in range(ay0, ay1):
                    p_y = a_y + off_y - t_y
                    for a_x in range(ax0, ax1):
                        out[c, b, p_y, a_x + dx] += Z[i, c, b, a_y, a_x]


def tap_sum_supports(array: np.ndarray) -> bool:
    """Whether the compiled shifted sum handles this array's dtype (float32, float64)."""
    return HAVE_NUMBA and array.dtype.type in (np.float32, np.float64)


def tap_sum_numba(Z: np.ndarray, out: np.ndarray, rows: np.ndarray, t0: int, T_x: int, offset: tuple[int, int]) -> None:
    """Add the blocks of flat taps ``t0 …`` in ``Z`` ``(n, C_out, B, A_y, A_x)`` into ``out`` ``(C_out, B, O_y, O_x)``, shifted.

    ``rows`` ``(T,)`` int64: output channels each tap may fill; ``offset`` is ``(off_y, off_x)``
    of :func:`lfdeconv.projector.correlate.correlate_col2im`.
    """
    _tap_sum_kernel(Z, out, rows, int(t0), int(T_x), int(offset[0]), int(offset[1]))
