"""``LightFieldProjector``: the forward model ``f = H g + b`` and its exact adjoint as an ``nn.Module``."""
from __future__ import annotations

from typing import Union

import numpy as np
import torch
from torch import nn

from . import functional as fn
from .mapping import TransposeMode, transpose_psf
from .psf import PSFShape, validate_psf

Background = Union[None, float, torch.Tensor, np.ndarray]


class LightFieldProjector(nn.Module):
    """Forward and back projection of a light field with PSF ``H`` (SPEC §2–3).

    Parameters
    ----------
    H : tensor or ndarray ``(n_z, n_y, n_x, n_t, n_s)``
        The PSF (float32 or float64, finite, nonnegative). Stored as the buffer ``H`` (the same
        tensor, not a copy). To make the projector differentiable with respect to the PSF, pass
        an ``nn.Parameter`` (registered as this module's parameter ``H``) or any tensor that
        requires grad, such as the output of a differentiable PSF simulator (kept as the buffer
        ``H``, so gradients reach it and whatever it was computed from). The polyphase weights
        are then rebuilt on every call.
    background : None, float, or tensor ``(Y, X)``
        The background ``b`` of the model ``f = H g + b``, in image units. It stays inside the
        model: :meth:`forward` adds it, :meth:`project` and :meth:`backproject` (the linear part
        and its adjoint) do not.
    transpose_mode : {"exact", "prevedel"}
        How the back projector's ``Ht`` is built (:func:`lfdeconv.transpose_psf`). Only ``"exact"``
        gives the true adjoint.

    Shapes
    ------
    volume ``(n_z, Y, X)`` or ``(B, n_z, Y, X)`` ↔ image ``(Y, X)`` or ``(B, Y, X)``, any ``Y``, ``X``.
    Voxel ``(y, x)`` sits over pixel ``(y, x)``; the lenslet lattice starts at index 0.

    Device and dtype follow the module (``.to()``); inputs must match the module's dtype.

    Memory: ``H`` plus the two polyphase weights, about ``|H| · (1 + 2 · n_y n_x T_y T_x / (n_t n_s))``
    where ``T ≈ n_t / n_y + 1`` taps per axis (SPEC §6; 3.3 × |H| for 15 × 15 classes and 181²
    kernels). Construction briefly adds one copy of ``Ht`` and of a zero-padded ``H``. See
    :attr:`nbytes`.
    """

    def __init__(self, H: torch.Tensor | np.ndarray, background: Background = None, *, transpose_mode: TransposeMode = "exact") -> None:
        super().__init__()
        self.shape: PSFShape = validate_psf(H)
        H_t = torch.as_tensor(H)
        self.psf_requires_grad = isinstance(H, nn.Parameter) or bool(H_t.requires_grad)
        if isinstance(H, nn.Parameter):
            self.H = H
        else:
            # Kept as given: wrapping a tensor that requires grad in a new nn.Parameter would cut
            # it from its graph (and from the caller's leaf), so no gradient would reach it.
            self.register_buffer("H", H_t)
        self.transpose_mode = transpose_mode
        Ht = transpose_psf(H_t.detach(), mode=transpose_mode)
        self.kernel_t: tuple[int, int] = (int(Ht.shape[3]), int(Ht.shape[4]))
        if not self.psf_requires_grad:
            # Cached polyphase weights (derived from H; not saved in the state dict).
            self.register_buffer("weight_forward", fn.polyphase_weight(H_t, depth_in_input=True), persistent=False)
            self.register_buffer("weight_back", fn.polyphase_weight(Ht, depth_in_input=False), persistent=False)
        del Ht
        self.flushed_subnormals = self._flush_subnormal_weights()
        self.set_background(background)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):  # type: ignore[override]
        """Load ``H`` (and the background) and rebuild the cached weights from the loaded ``H``.

        The weights are not in the state dict; without the rebuild, a projector that loads
        another PSF would keep projecting with the one it was built with.
        """
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        if not self.psf_requires_grad and prefix + "H" in state_dict:
            validate_psf(self.H)
            with torch.no_grad():
                Ht = transpose_psf(self.H, mode=self.transpose_mode)
                self.weight_forward = fn.polyphase_weight(self.H, depth_in_input=True)
                self.weight_back = fn.polyphase_weight(Ht, depth_in_input=False)
            self.flushed_subnormals = self._flush_subnormal_weights()

    def _flush_subnormal_weights(self) -> int:
        """Set subnormal weight entries (``0 < |w| < finfo.tiny``) to 0; return how many there were.

        Subnormal operands slow CPU GEMMs 15–20×, and their contribution is below the dtype's
        resolution relative to any normal PSF value. Called again after every ``.to()``, since a
        float64 → float32 conversion can create them.
        """
        if self.psf_requires_grad:
            return 0
        count = 0
        for w in (self.weight_forward, self.weight_back):
            if not w.is_floating_point():
                continue
            tiny = torch.finfo(w.dtype).tiny
            for tap in w:  # one tap at a time keeps the temporary mask small
                mask = (tap != 0) & (tap.abs() < tiny)
                n = int(mask.sum())
                if n:
                    tap.masked_fill_(mask, 0)
                    count += n
        return count

    def _apply(self, fn, *args, **kwargs):  # type: ignore[override]
        out = super()._apply(fn, *args, **kwargs)
        if hasattr(self, "weight_forward"):
            self.flushed_subnormals = self._flush_subnormal_weights()
        return out

    # -- configuration -------------------------------------------------------------------------
    @property
    def n_z(self) -> int:
        return self.shape.n_z

    @property
    def period(self) -> tuple[int, int]:
        return self.shape.period

    @property
    def dtype(self) -> torch.dtype:
        return self.H.dtype

    @property
    def device(self) -> torch.device:
        return self.H.device

    @property
    def nbytes(self) -> int:
        """Bytes held by this projector's tensors (PSF, cached weights, background)."""
        return sum(t.numel() * t.element_size() for t in self.buffers()) + sum(
            p.numel() * p.element_size() for p in self.parameters()
        )

    def set_background(self, background: Background) -> None:
        """Set ``b``: None (no background), a nonnegative scalar, or a nonnegative image ``(Y, X)``."""
        if background is None:
            self.register_buffer("background", None)
            return
        b = torch.as_tensor(background, dtype=self.H.dtype, device=self.H.device)
        if b.ndim not in (0, 2):
            raise ValueError(f"background must be a scalar or an image (Y, X); got shape {tuple(b.shape)}")
        if not bool(torch.isfinite(b).all()) or bool((b < 0).any()):
            raise ValueError("background must be finite and nonnegative (it is an expected photon level, not a correction)")
        self.register_buffer("background", b)

    def transposed_psf(self) -> torch.Tensor:
        """``Ht`` of this projector's PSF (computed on demand; see :func:`lfdeconv.transpose_psf`)."""
        return transpose_psf(self.H.detach(), mode=self.transpose_mode)

    # -- checks --------------------------------------------------------------------------------
    def _check(self, x: torch.Tensor, kind: str) -> tuple[torch.Tensor, bool]:
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{kind} must be a torch.Tensor, got {type(x).__name__}")
        if not x.is_floating_point():
            raise TypeError(f"{kind} has dtype {x.dtype}; convert it to {self.dtype} first, e.g. x.to({self.dtype})")
        if x.dtype != self.dtype:
            raise TypeError(
                f"{kind} has dtype {x.dtype} but the projector is {self.dtype}; "
                f"call projector.to({x.dtype}) or convert the {kind}"
            )
        if x.device != self.device:
            raise ValueError(
                f"{kind} is on {x.device} but the projector is on {self.device}; "
                f"call projector.to({str(x.device)!r}) or move the {kind} with .to({str(self.device)!r})"
            )
        if kind == "volume":
            if x.ndim not in (3, 4):
                raise ValueError(f"volume must be (n_z, Y, X) or (B, n_z, Y, X); got {x.ndim}-D shape {tuple(x.shape)}")
            if x.shape[-3] != self.n_z:
                raise ValueError(f"volume has {x.shape[-3]} depths but the PSF has n_z={self.n_z}")
            batched = x.ndim == 4
            return (x if batched else x[None]), batched
        if x.ndim not in (2, 3):
            raise ValueError(f"image must be (Y, X) or (B, Y, X); got {x.ndim}-D shape {tuple(x.shape)}")
        batched = x.ndim == 3
        return (x if batched else x[None]), batched

    def _forward_weight(self) -> torch.Tensor:
        if not self.psf_requires_grad:
            return self.weight_forward
        return fn.polyphase_weight(self.H, depth_in_input=True)

    def _back_weight(self) -> torch.Tensor:
        if not self.psf_requires_grad:
            return self.weight_back
        Ht = transpose_psf(self.H, mode=self.transpose_mode)  # torch path: differentiable
        return fn.polyphase_weight(Ht, depth_in_input=False)

    # -- operators -----------------------------------------------------------------------------
    def project(self, volume: torch.Tensor) -> torch.Tensor:
        """The linear part ``H g``: volume ``([B,] n_z, Y, X)`` → image ``([B,] Y, X)``."""
        v, batched = self._check(volume, "volume")
        out = fn.forward_project(v, self._forward_weight(), self.period, self.shape.kernel)
        return out if batched else out[0]

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        """The model ``H g + b``: volume ``([B,] n_z, Y, X)`` → expected image ``([B,] Y, X)``."""
        out = self.project(volume)
        if self.background is not None:
            if self.background.ndim == 2 and tuple(self.background.shape) != tuple(out.shape[-2:]):
                raise ValueError(f"background image has shape {tuple(self.background.shape)} but the image is {tuple(out.shape[-2:])}")
            out = out + self.background
        return out

    def backproject(self, image: torch.Tensor) -> torch.Tensor:
        """``Hᵀ f`` with ``Ht`` (SPEC §3): image ``([B,] Y, X)`` → volume ``([B,] n_z, Y, X)``."""
        f, batched = self._check(image, "image")
        out = fn.back_project(f, self._back_weight(), self.period, self.kernel_t)
        return out if batched else out[0]

    def sensitivity(self, shape: tuple[int, int]) -> torch.Tensor:
        """``Hᵀ 1`` for an image of ``shape`` ``(Y, X)``: how much each voxel is seen, ``(n_z, Y, X)``."""
        ones = torch.ones(shape, dtype=self.dtype, device=self.device)
        return self.backproject(ones)

    def extra_repr(self) -> str:
        s = self.shape
        return (
            f"n_z={s.n_z}, period=({s.n_y}, {s.n_x}), kernel=({s.n_t}, {s.n_s}), "
            f"background={'none' if self.background is None else tuple(self.background.shape) or 'scalar'}"
        )
