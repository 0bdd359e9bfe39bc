"""PSF layout and validation: the one home for what a light-field PSF array must look like.

Layout (docs/theory.md#layout): ``H`` and ``Ht`` are 5-D arrays ``(n_z, n_y, n_x, n_t, n_s)``:

====  ==========================================================================
axis  meaning
====  ==========================================================================
0     depth ``z``
1     class row ``n_y`` (voxel class for ``H``, pixel class for ``Ht``)
2     class column ``n_x``
3     kernel row ``n_t`` (centre ``n_t // 2``)
4     kernel column ``n_s`` (centre ``n_s // 2``)
====  ==========================================================================

A class is the position modulo the lenslet period: class ``(y mod n_y, x mod n_x)``, with the
lattice starting at pixel index 0.
"""
from __future__ import annotations

import math
from typing import NamedTuple, Union

import numpy as np
import torch

ArrayLike = Union[torch.Tensor, np.ndarray]

PSF_AXES: tuple[str, ...] = ("z", "class_y", "class_x", "kernel_y", "kernel_x")


class PSFShape(NamedTuple):
    """The five sizes of a PSF array, in layout order."""

    n_z: int
    n_y: int
    n_x: int
    n_t: int
    n_s: int

    @property
    def period(self) -> tuple[int, int]:
        """Lenslet period in pixels, ``(n_y, n_x)``."""
        return (self.n_y, self.n_x)

    @property
    def kernel(self) -> tuple[int, int]:
        """Kernel size in pixels, ``(n_t, n_s)``."""
        return (self.n_t, self.n_s)

    @property
    def center(self) -> tuple[int, int]:
        """Kernel centre ``(c_t, c_s) = (n_t // 2, n_s // 2)``."""
        return (self.n_t // 2, self.n_s // 2)


def psf_shape(shape: tuple[int, ...] | torch.Size, name: str = "H") -> PSFShape:
    """Check that ``shape`` is a 5-D PSF shape with all sizes ≥ 1 and return it named."""
    shape = tuple(int(s) for s in shape)
    if len(shape) != 5:
        raise ValueError(
            f"{name} must be 5-D (n_z, n_y, n_x, n_t, n_s) = (depth, class row, class column, "
            f"kernel row, kernel column); got {len(shape)}-D shape {shape}. "
            "A MATLAB array loaded with scipy.io.loadmat needs H.transpose(4, 2, 3, 0, 1); "
            "lfdeconv.io reads .mat files in the right order."
        )
    if min(shape) < 1:
        raise ValueError(f"{name} has an empty axis: shape {shape}; every size must be at least 1")
    return PSFShape(*shape)


def odd_kernel_shape(shape: tuple[int, ...] | torch.Size) -> PSFShape:
    """The shape after :func:`pad_kernel_to_odd`: even kernel sizes grow by one."""
    s = psf_shape(shape)
    return PSFShape(s.n_z, s.n_y, s.n_x, s.n_t | 1, s.n_s | 1)


def pad_kernel_to_odd(H: ArrayLike) -> ArrayLike:
    """Pad an even kernel size with one zero row/column at the *high*-index end.

    This keeps the forward model unchanged (the centre ``n // 2`` does not move) and makes the
    size odd, which the exact transpose needs (docs/theory.md#the-index-mapping-h-ht). Padding at the low end would shift the
    centre and change the model. Odd sizes are returned as they are (no copy).
    """
    s = psf_shape(H.shape)
    pad_t, pad_s = 1 - s.n_t % 2, 1 - s.n_s % 2
    if not (pad_t or pad_s):
        return H
    if isinstance(H, torch.Tensor):
        return torch.nn.functional.pad(H, (0, pad_s, 0, pad_t))
    return np.pad(H, ((0, 0), (0, 0), (0, 0), (0, pad_t), (0, pad_s)))


def validate_psf(H: ArrayLike, name: str = "H", *, check_values: bool = True) -> PSFShape:
    """Check a PSF array and return its :class:`PSFShape`.

    Raises
    ------
    TypeError
        If ``H`` is not a tensor/ndarray or has an integer, boolean or complex dtype.
    ValueError
        If ``H`` is not 5-D, has an empty axis, or (with ``check_values``) holds non-finite
        or negative values, or no value at least the dtype's smallest normal number (an all-zero
        PSF, or one so dim that its values are subnormal).
    """
    if not isinstance(H, (torch.Tensor, np.ndarray)):
        raise TypeError(f"{name} must be a torch.Tensor or numpy.ndarray, got {type(H).__name__}")
    shape = psf_shape(H.shape, name)
    is_float = H.is_floating_point() if isinstance(H, torch.Tensor) else np.issubdtype(H.dtype, np.floating)
    if not is_float:
        raise TypeError(
            f"{name} has dtype {H.dtype}; a PSF must be floating point (float32 or float64). "
            f"Convert it first, e.g. H.to(torch.float32) or H.astype(np.float32)."
        )
    if check_values:
        t = torch.as_tensor(H) if isinstance(H, np.ndarray) else H.detach()
        # the usual case in two reading passes per depth (amin, amax: NaN propagates, ±Inf shows);
        # the checks below count and locate bad values only where there are some
        tiny = float(torch.finfo(t.dtype).tiny)
        ranges = [(float(d.amin()), float(d.amax())) for d in t]
        if all(math.isfinite(lo) and math.isfinite(hi) and lo >= 0 for lo, hi in ranges) and max(hi for _, hi in ranges) >= tiny:
            return shape
        finite = torch.isfinite(t)
        if not bool(finite.all()):
            bad = int((~finite).sum())
            raise ValueError(f"{name} holds {bad} non-finite value(s) (NaN or Inf); a PSF must be finite")
        if bool((t < 0).any()):
            raise ValueError(
                f"{name} holds negative values (minimum {float(t.min()):.3g}); a PSF is an intensity "
                "and must be nonnegative. Clamp measured noise first, e.g. H.clamp(min=0)."
            )
        peak = float(t.max())
        tiny = float(torch.finfo(t.dtype).tiny)
        if peak < tiny:
            what = "is all zeros" if peak == 0.0 else f"has its largest value {peak:.3g} below the smallest normal {t.dtype} number {tiny:.3g}"
            raise ValueError(
                f"{name} {what}: such a PSF sees nothing and cannot be reconstructed with. "
                "Check that the right file or array was given; a PSF scaled far down can be normalized, e.g. H / H.max()"
            )
    return shape
