"""Checks and dtype policy for measured images, shared by every reconstruction method.

Policy (as scikit-image does it): float32 and float64 are kept; float16 and bfloat16 are
computed in float32, integer images (photon counts, uint16 camera frames) in float32 unless a
dtype is asked for. The result says which dtype was used. Nothing is ever rescaled or clipped
silently: negative values are an error unless the caller asks to clamp them.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from lfdeconv.core.psf import ArrayLike


class NegativeImageError(ValueError):
    """An image holds negative values and clamping was not asked for; ``count`` and ``minimum`` say how many and how low."""

    def __init__(self, message: str, count: int, minimum: float) -> None:
        super().__init__(message)
        self.count, self.minimum = count, minimum


class PreparedImage(NamedTuple):
    """An image ready for reconstruction, with a note of what was done to it."""

    image: torch.Tensor  # (Y, X) or (B, Y, X), compute dtype
    input_dtype: str
    compute_dtype: torch.dtype
    clamped_pixels: int


def compute_dtype_for(dtype: torch.dtype) -> torch.dtype:
    """float64 stays float64; float32 stays float32; everything else (float16, bfloat16, ints) is float32."""
    return dtype if dtype in (torch.float32, torch.float64) else torch.float32


def prepare_image(
    image: ArrayLike,
    *,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
    clamp_negative: bool = False,
) -> PreparedImage:
    """Validate a measured image ``(Y, X)`` or batch ``(B, Y, X)`` and convert it to the compute dtype.

    Raises
    ------
    TypeError
        For non-numeric or complex data.
    ValueError
        For the wrong number of dimensions, NaN or Inf, finite values that the compute dtype cannot
        hold (a float64 image beyond float32's range, or entirely below its normal range), or
        negative values (unless ``clamp_negative=True``, which sets them to 0 and reports how many).

    Integer counts are converted exactly (through float64) to the compute dtype: a float64
    projector gets every count below 2⁵³ unchanged.
    """
    integer_counts = False
    if isinstance(image, np.ndarray):
        input_dtype = str(image.dtype)
        if image.dtype.kind not in "fiub":
            raise TypeError(f"image has dtype {image.dtype}; expected real numbers (float or integer counts)")
        integer_counts = image.dtype.kind in "iub"
        # integer counts go through float64, which holds every count below 2**53 exactly; native byte order for torch
        native = np.float64 if integer_counts else image.dtype.newbyteorder("=")
        t = torch.from_numpy(np.ascontiguousarray(image, dtype=native))
    elif isinstance(image, torch.Tensor):
        input_dtype = str(image.dtype).replace("torch.", "")
        if image.is_complex():
            raise TypeError(f"image has dtype {image.dtype}; expected real numbers (float or integer counts)")
        integer_counts = not image.is_floating_point()
        t = image.detach()
    else:
        raise TypeError(f"image must be a torch.Tensor or numpy.ndarray, got {type(image).__name__}")
    if t.ndim not in (2, 3):
        raise ValueError(f"image must be (Y, X) or a batch (B, Y, X); got {t.ndim}-D shape {tuple(t.shape)}")
    target = dtype if dtype is not None else torch.float32 if integer_counts else compute_dtype_for(t.dtype)
    finite = torch.isfinite(t)
    if not bool(finite.all()):
        raise ValueError(
            f"image holds {int((~finite).sum())} NaN or Inf value(s); remove or mask them before reconstructing"
        )
    source = t
    t = t.to(device=device, dtype=target)
    _check_range(source, t)
    negative = t < 0
    n_negative = int(negative.sum())
    if n_negative:
        if not clamp_negative:
            raise NegativeImageError(
                f"image holds {n_negative} negative value(s) (minimum {float(t.min()):.3g}). Photon data are "
                "nonnegative: do not subtract the background from the data, model it with background=...; "
                "or pass clamp_negative=True to set negative pixels to 0.",
                n_negative, float(t.min()),
            )
        t = t.clamp(min=0)
    return PreparedImage(t, input_dtype, target, n_negative)


def _check_range(source: torch.Tensor, converted: torch.Tensor) -> None:
    """Raise if converting the finite image ``source`` to ``converted.dtype`` overflowed or left no normal value."""
    if not source.is_floating_point():
        return  # integer counts: every integer type fits float32's range
    wide, narrow = torch.finfo(source.dtype), torch.finfo(converted.dtype)
    if narrow.max >= wide.max and narrow.tiny <= wide.tiny:
        return  # the range is kept
    name = str(converted.dtype).replace("torch.", "")
    peak = float(source.abs().max()) if source.numel() else 0.0
    advice = ("compute in float64 (a float64 projector: projector.to(torch.float64); in a run config, dtype: float64) "
              "or rescale the data")
    if not bool(torch.isfinite(converted).all()):
        raise ValueError(
            f"image values reach {peak:.3g}, beyond the range of {name} (largest {narrow.max:.3g}): the data are "
            f"finite but would become Inf in {name}; {advice}"
        )
    if 0.0 < peak < narrow.tiny:
        raise ValueError(
            f"image values are at most {peak:.3g}, below the normal range of {name} (smallest {narrow.tiny:.3g}): "
            f"they would lose their precision or become 0 in {name}; {advice}"
        )
