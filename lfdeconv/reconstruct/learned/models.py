"""Networks that reconstruct a volume from a light-field image, built on the exact operator ``A`` and ``Aᵀ``.

:class:`UnrolledRL` runs a few Richardson–Lucy steps with the projector's autograd pair (so the
gradient of every step goes through the exact ``Hᵀ``), each followed by a small learned 3-D CNN
correction. :class:`DirectUNet` is a VCD-Net-style baseline: the normalised back projection into a
small 3-D U-Net. Both map an image ``(B, Y, X)`` to a volume ``(B, n_z, V_y, V_x)`` in photons, and
both have a ``config`` dict from which :func:`build_model` rebuilds them for a projector.

Both are scale-equivariant by construction: the CNNs see volumes divided by a per-image scale
(the largest value of the current estimate) and their output is multiplied back, so a network
trained at some photon levels applies at others.
"""
from __future__ import annotations

from typing import Any, Mapping

import torch
import torch.nn.functional as F
from torch import nn

from lfdeconv.config.schema import ConfigError
from lfdeconv.projector.module import LightFieldProjector

__all__ = ["MODEL_KINDS", "Correction", "DirectUNet", "PlaneCorrection", "UnrolledRL", "build_model", "learned_state_dict",
           "lenslet_phase_channels"]

MODEL_KINDS = ("unrolled", "direct")
_TINY = 1e-12


def _conv_block(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv3d(c_in, c_out, 3, padding=1), nn.LeakyReLU(0.1))


class Correction(nn.Module):
    """A small 3-D CNN ``(B, c_in, n_z, V_y, V_x) → (B, 1, n_z, V_y, V_x)``; its last layer starts at zero."""

    def __init__(self, c_in: int, channels: int, layers: int) -> None:
        super().__init__()
        blocks = [_conv_block(c_in, channels)] + [_conv_block(channels, channels) for _ in range(layers - 1)]
        self.body = nn.Sequential(*blocks)
        self.head = nn.Conv3d(channels, 1, 3, padding=1)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.body(x))


class PlaneCorrection(nn.Module):
    """A small CNN over a volume whose convolutions are 3 × 3 laterally and span every depth (planes as channels).

    ``(B, c_in, V_y, V_x) → (B, n_out, V_y, V_x)``; its last layer starts at zero. For the few
    depths of a light-field volume this mixes all depths at once, and runs about ten times faster
    on a CPU than 3 × 3 × 3 convolutions of the same width.
    """

    def __init__(self, c_in: int, n_out: int, channels: int, layers: int) -> None:
        super().__init__()
        blocks: list[nn.Module] = []
        for i in range(layers):
            blocks += [nn.Conv2d(c_in if i == 0 else channels, channels, 3, padding=1), nn.LeakyReLU(0.1)]
        self.body = nn.Sequential(*blocks)
        self.head = nn.Conv2d(channels, n_out, 3, padding=1)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.body(x))


class PlaneUNet(nn.Module):
    """A 2-D U-Net with the depths as channels: ``(B, c_in, V_y, V_x) → (B, n_out, V_y, V_x)``.

    ``levels`` levels of two 3 × 3 convolutions, ``channels · 2^level`` wide, max-pooling by 2 and
    skip connections: a receptive field of about ``6 · 2^levels`` voxels. ``zero_head``: the last
    layer starts at zero (a correction that starts as none).
    """

    def __init__(self, c_in: int, n_out: int, channels: int, levels: int, zero_head: bool = False) -> None:
        super().__init__()
        widths = [channels * 2**i for i in range(levels + 1)]
        self.down = nn.ModuleList(_conv2d_pair(a, c) for a, c in zip([c_in] + widths[:-1], widths))
        self.up = nn.ModuleList(_conv2d_pair(widths[i + 1] + widths[i], widths[i]) for i in range(levels))
        self.head = nn.Conv2d(channels, n_out, 1)
        if zero_head:
            nn.init.zeros_(self.head.weight)
            nn.init.zeros_(self.head.bias)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        skips = []
        for i, block in enumerate(self.down):
            if i > 0:
                skips.append(h)
                h = F.max_pool2d(h, 2, ceil_mode=True)
            h = block(h)
        for i in reversed(range(len(self.up))):
            skip = skips[i]
            h = F.interpolate(h, size=skip.shape[-2:], mode="nearest")
            h = self.up[i](torch.cat([h, skip], dim=1))
        return self.head(h)


class _OnOperator(nn.Module):
    """Shared parts: the projector, the background of a call, ``Aᵀ1`` per image shape."""

    def __init__(self, projector: LightFieldProjector) -> None:
        super().__init__()
        if not isinstance(projector, LightFieldProjector):
            raise TypeError(f"projector must be a LightFieldProjector, got {type(projector).__name__}")
        if projector.psf_requires_grad:
            raise ValueError("build the network's projector from a detached PSF (LightFieldProjector(H.detach()))")
        self.projector = projector
        self._sensitivity: dict[tuple, torch.Tensor] = {}

    def sensitivity(self, image_shape: tuple[int, int]) -> torch.Tensor:
        """``Aᵀ1`` ``(n_z, V_y, V_x)`` for images of ``image_shape`` (cached; zeros raised to a floor)."""
        P = self.projector
        key = (tuple(image_shape), P.device, P.dtype)
        if key not in self._sensitivity:
            with torch.no_grad():
                s = P.sensitivity(tuple(image_shape))
            self._sensitivity = {key: s.clamp_min(float(s.max()) * 1e-6 + _TINY)}
        return self._sensitivity[key]

    def clear_cache(self) -> None:
        """Forget the cached ``Aᵀ1`` (after changing the projector's gain in place, or to time a first call)."""
        self._sensitivity = {}

    def background_for(self, image: torch.Tensor, background: Any) -> torch.Tensor:
        """``b`` as a tensor broadcastable to ``image`` ``(B, Y, X)``: given, else the projector's, else 0."""
        if background is None:
            background = self.projector.background
        if background is None:
            return torch.zeros((), dtype=image.dtype, device=image.device)
        b = torch.as_tensor(background, dtype=image.dtype, device=image.device)
        return b.reshape(-1, 1, 1) if b.ndim == 1 else b

    @staticmethod
    def batched(image: torch.Tensor) -> tuple[torch.Tensor, bool]:
        if image.ndim not in (2, 3):
            raise ValueError(f"image must be (Y, X) or (B, Y, X), got shape {tuple(image.shape)}")
        return (image, True) if image.ndim == 3 else (image[None], False)


class UnrolledRL(_OnOperator):
    """``steps`` Richardson–Lucy steps with the exact operator, each followed by a learned correction.

    Step ``k``: ``u = Aᵀ(f / (A x + b)) / Aᵀ1`` (the RL ratio, through the projector's autograd
    pair), ``x ← x · u^{α_k}`` (``α_k > 0`` learned, 1 at the start: plain RL), then
    ``x ← max(x + s · CNN_k([x / s, u − 1, φ]), 0)`` with ``s`` the estimate's largest value per image
    and ``φ`` where each voxel lies under its lenslet (cos, sin of its phase per axis; light-field
    artifacts are lenslet-periodic, and a convolution alone cannot tell the phase).
    The CNNs' last layers start at zero, so an untrained network is ``steps`` iterations of RL from
    the mean flux.

    Parameters
    ----------
    projector : the model ``A`` (gain included); the call's background ``b`` is given or the projector's.
    steps : number of unrolled steps ``K`` (each costs one forward and one back projection).
    shared : one CNN (and one ``α``) for every step instead of one per step.
    channels, layers : width and number of hidden convolutions of each CNN.
    lenslet_phase : give the CNNs the lenslet phase ``φ`` (4 channels).
    final_levels : the last step's correction is a :class:`PlaneUNet` of this many levels (a receptive
        field of about ``6 · 2^levels`` voxels, for what the few RL steps leave blurred); 0: a plain CNN.
    conv : ``"planes"`` (default): each CNN is a :class:`PlaneCorrection`, 3 × 3 convolutions that
        span every depth (the depths as channels; about ten times faster on a CPU); ``"3d"``:
        3 × 3 × 3 convolutions (:class:`Correction`), which do not tie the CNN to the number of depths.
    """

    def __init__(self, projector: LightFieldProjector, steps: int = 4, shared: bool = False, channels: int = 32,
                 layers: int = 2, lenslet_phase: bool = True, conv: str = "planes", final_levels: int = 2) -> None:
        super().__init__(projector)
        if steps < 1 or channels < 1 or layers < 1:
            raise ValueError(f"steps, channels and layers must be ≥ 1, got {steps}, {channels}, {layers}")
        if conv not in ("planes", "3d"):
            raise ValueError(f"conv must be 'planes' (3 x 3 convolutions across all depths) or '3d' (3 x 3 x 3), got {conv!r}")
        self.config = {"kind": "unrolled", "steps": int(steps), "shared": bool(shared), "channels": int(channels),
                       "layers": int(layers), "lenslet_phase": bool(lenslet_phase), "conv": conv,
                       "final_levels": int(final_levels)}
        if final_levels < 0 or (final_levels and (conv != "planes" or shared)):
            raise ValueError("final_levels (a U-Net as the last step's correction) needs conv='planes' and shared=False; "
                             f"got final_levels={final_levels}, conv={conv!r}, shared={shared}")
        n_nets, n_z, extra = 1 if shared else steps, projector.n_z, 4 if lenslet_phase else 0
        if conv == "planes":
            self.corrections = nn.ModuleList(PlaneCorrection(2 * n_z + extra, n_z, channels, layers) for _ in range(n_nets))
            if final_levels:
                self.corrections[-1] = PlaneUNet(2 * n_z + extra, n_z, channels, final_levels, zero_head=True)
        else:
            self.corrections = nn.ModuleList(Correction(2 + extra, channels, layers) for _ in range(n_nets))
        self.log_alpha = nn.Parameter(torch.zeros(n_nets, dtype=projector.dtype))  # α = exp(log α), 1 at the start
        self.to(projector.dtype)

    def correction(self, j: int, relative: torch.Tensor, ratio: torch.Tensor) -> torch.Tensor:
        """CNN ``j`` on the estimate over its scale and the RL ratio less 1, both ``(B, n_z, V_y, V_x)``."""
        B, n_z, V_y, V_x = relative.shape
        phase = (lenslet_phase_channels(self.projector, (V_y, V_x), relative.dtype, relative.device)
                 if self.config["lenslet_phase"] else None)
        if self.config["conv"] == "planes":
            features = [relative, ratio] + ([phase[:, :, 0].expand(B, -1, -1, -1)] if phase is not None else [])
            return self.corrections[j](torch.cat(features, dim=1))
        features = [relative[:, None], ratio[:, None]] + ([phase.expand(B, -1, n_z, -1, -1)] if phase is not None else [])
        return self.corrections[j](torch.cat(features, dim=1))[:, 0]

    def forward(self, image: torch.Tensor, background: Any = None) -> torch.Tensor:
        """Image ``(B, Y, X)`` or ``(Y, X)`` in counts → volume ``(B, n_z, V_y, V_x)`` (or unbatched) in photons."""
        f, batched = self.batched(image)
        P, b = self.projector, self.background_for(f, background)
        shape = tuple(f.shape[-2:])
        sens = self.sensitivity(shape)
        flux = (f - b).flatten(1).sum(1).clamp_min(0) / sens.sum()  # the mean flux, as RL starts
        x = flux.reshape(-1, 1, 1, 1).clamp_min(_TINY) * torch.ones((f.shape[0],) + tuple(sens.shape), dtype=f.dtype,
                                                                      device=f.device)
        for k in range(self.config["steps"]):
            j = 0 if self.config["shared"] else k
            expected = (P.forward_project(x, image_shape=shape) + b).clamp_min(_TINY)
            ratio = P.back_project(f / expected) / sens
            x = x * ratio.clamp_min(_TINY) ** torch.exp(self.log_alpha[j])
            scale = x.flatten(1).amax(1).clamp_min(_TINY).reshape(-1, 1, 1, 1)
            x = torch.relu(x + scale * self.correction(j, x / scale, ratio - 1.0))
        return x if batched else x[0]


class DirectUNet(_OnOperator):
    """VCD-Net-style baseline: ``Aᵀ(f − b) / Aᵀ1`` (normalised back projection) → U-Net → volume.

    As VCD-Net, a 2-D U-Net whose channels carry the depths: the back projection's ``n_z`` planes
    (and the lenslet phase, 4 channels) in, ``n_z`` planes out. ``levels`` levels of two 3 × 3
    convolutions, ``channels · 2^level`` wide, max-pooling by 2 and skip connections; a
    nonnegative output (softplus) scaled back by the input's largest value. One back projection
    and no physics after it.
    """

    def __init__(self, projector: LightFieldProjector, channels: int = 32, levels: int = 2) -> None:
        super().__init__(projector)
        if channels < 1 or levels < 0:
            raise ValueError(f"channels must be ≥ 1 and levels ≥ 0, got {channels}, {levels}")
        self.config = {"kind": "direct", "channels": int(channels), "levels": int(levels)}
        n_z = projector.n_z
        self.unet = PlaneUNet(n_z + 4, n_z, channels, levels)
        self.to(projector.dtype)

    def forward(self, image: torch.Tensor, background: Any = None) -> torch.Tensor:
        """Image ``(B, Y, X)`` or ``(Y, X)`` in counts → volume ``(B, n_z, V_y, V_x)`` (or unbatched) in photons."""
        f, batched = self.batched(image)
        b = self.background_for(f, background)
        start = self.projector.back_project(f - b) / self.sensitivity(tuple(f.shape[-2:]))
        scale = start.flatten(1).amax(1).clamp_min(_TINY).reshape(-1, 1, 1, 1)
        phase = lenslet_phase_channels(self.projector, tuple(start.shape[-2:]), start.dtype, start.device)
        h = torch.cat([start / scale, phase[:, :, 0].expand(start.shape[0], -1, -1, -1)], dim=1)
        x = F.softplus(self.unet(h)) * scale
        return x if batched else x[0]


def _conv2d_pair(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1), nn.LeakyReLU(0.1), nn.Conv2d(c_out, c_out, 3, padding=1),
                         nn.LeakyReLU(0.1))


def lenslet_phase_channels(projector: LightFieldProjector, lateral: tuple[int, int], dtype: torch.dtype,
                           device: torch.device) -> torch.Tensor:
    """Where each voxel lies under its lenslet: ``(1, 4, 1, V_y, V_x)``, cos and sin of ``2π (v mod s) / s`` per axis."""
    s_y, s_x = projector.voxels_per_lenslet
    ang_y = 2 * torch.pi * (torch.arange(lateral[0], dtype=dtype, device=device) % s_y) / s_y
    ang_x = 2 * torch.pi * (torch.arange(lateral[1], dtype=dtype, device=device) % s_x) / s_x
    ones = torch.ones(lateral, dtype=dtype, device=device)
    channels = [ang_y.cos()[:, None] * ones, ang_y.sin()[:, None] * ones, ang_x.cos()[None, :] * ones,
                ang_x.sin()[None, :] * ones]
    return torch.stack(channels)[None, :, None]


def build_model(config: Mapping[str, Any], projector: LightFieldProjector) -> nn.Module:
    """The network a ``config`` dict describes (``model.config``), on ``projector``; ConfigError names a bad key."""
    options = dict(config)
    kind = options.pop("kind", None)
    classes = {"unrolled": UnrolledRL, "direct": DirectUNet}
    if kind not in classes:
        raise ConfigError(f"model.kind: {kind!r} is not a network; choose one of {list(MODEL_KINDS)}")
    try:
        return classes[kind](projector, **options)
    except TypeError as exc:
        raise ConfigError(f"model: {exc} (keys of a {kind!r} model: "
                          f"{list(classes[kind].__init__.__code__.co_varnames[2:classes[kind].__init__.__code__.co_argcount])})") from exc


def learned_state_dict(model: nn.Module) -> dict[str, torch.Tensor]:
    """The model's learned tensors: its state dict without the projector's (the PSF is not a weight)."""
    return {k: v for k, v in model.state_dict().items() if not k.startswith("projector.")}
