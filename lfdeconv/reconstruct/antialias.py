"""Depth-dependent anti-aliasing filters for light-field deconvolution (after Stefanoiu et al. 2019).

Why: a light-field microscope samples a point at depth ``z`` with as many lenslets as its defocused
cone covers. Near the native focal plane that is one lenslet, so the volume there is sampled only
at the lenslet pitch, and Richardson–Lucy fills the missing frequencies with a blocky,
lenslet-periodic pattern. Stefanoiu, Page, Symvoulidis, Westmeyer and Lasser, "Artifact-free
deconvolution in light field microscopy", Optics Express 27(22):31644 (2019), remove it by
low-passing the estimate at every iteration with a filter whose cutoff is the light field's own
sampling rate at that depth.

Formula (object space, µm). With the lenslet pitch in the sample ``p = N · (pixel / M)`` and the
objective's half-angle ``θ = asin(NA / n)``, a point at depth ``z`` blurs on the native image plane
into a disc of radius ``R(z) = |z| · tan θ``, which ``K(z) = max(1, 2 R(z) / p)`` lenslets per axis
sample. The light field's lateral sampling period at that depth is therefore

    w(z) = p / K(z) = min(p, p² / (2 |z| tan θ))

(the lenslet pitch at and near the native plane, shrinking as ``1/|z|`` away from it). The filter
is the separable Lanczos-``a`` windowed sinc of cutoff ``1 / (2 w)``, in voxels ``ω = w / voxel``:

    h(x) = sinc(x / ω) · sinc(x / (a ω))  for |x| < a ω,  0 elsewhere,   normalized to Σ h = 1,

applied as a normalized convolution (divided by the filtered ones, so a constant volume is left
unchanged, edges included) and clamped at 0 (RL's estimate must stay nonnegative; the sinc has
negative lobes). Depths whose ``ω ≤ 1`` voxel are not filtered. This is the geometric sampling
argument of Stefanoiu et al. Sec. 3 in closed form, for an aplanatic objective with the
lenslets' f-number matched to it; oLaF / pyolaf use the same Lanczos-windowed sinc.

The filter is in torch and differentiable (two grouped 1-D convolutions per axis); its cost is
``2 · (2⌈a ω⌉ + 1)`` multiply–adds per voxel, far below a projection's ``n_t · n_s``.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

#: Lanczos window order ``a`` (lobes of the sinc kept on each side).
LANCZOS_ORDER = 2


def sampling_period_um(depths_um: Sequence[float], lenslet_pitch_um: float, na: float, immersion_index: float) -> list[float]:
    """``w(z) = min(p, p² / (2 |z| tan θ))``: the light field's lateral sampling period at each depth, µm (object space).

    ``lenslet_pitch_um`` is the lenslet pitch in the sample (pitch / total magnification); ``θ = asin(NA / n)``.
    """
    if not 0 < na < immersion_index:
        raise ValueError(f"need 0 < NA < n for the objective's cone, got NA={na}, n={immersion_index}")
    if not lenslet_pitch_um > 0:
        raise ValueError(f"lenslet_pitch_um must be > 0, got {lenslet_pitch_um}")
    tan_theta = math.tan(math.asin(na / immersion_index))
    p = float(lenslet_pitch_um)
    return [p if z == 0 else min(p, p * p / (2.0 * abs(float(z)) * tan_theta)) for z in depths_um]


def pixel_ray_slopes(optics, axis: int = 1) -> list[float]:
    """``tan α_u`` of the chief ray of each pixel ``u`` behind a lenslet, in the sample, along ``axis`` (1: columns).

    Pinhole model of the lenslet: pixel ``u`` of ``N`` sits ``s_u = (u − (N − 1)/2) · pitch / N`` from the
    lenslet's axis on the sensor and takes the ray of image-side slope ``s_u / f_microlens``; the
    objective maps it into the sample by the sine condition, ``n sin α = M sin α'``. Pixels whose ray
    lies outside the objective's aperture (``sin α ≥ NA / n``) see no light and are left out.
    """
    n_px = int(optics.period[axis])
    pitch_sensor = float(optics.pitch_um)
    focal = float(optics.sensor_distance_um)
    slopes = []
    for u in range(n_px):
        offset = (u - (n_px - 1) / 2) * pitch_sensor / n_px
        sin_alpha = optics.magnification * math.sin(math.atan(offset / focal)) / optics.immersion_index
        if abs(sin_alpha) < optics.na / optics.immersion_index:
            slopes.append(math.tan(math.asin(sin_alpha)))
    return slopes


def sample_gap_um(depths_um: Sequence[float], lenslet_pitch_um: float, slopes: Sequence[float],
                  reach: str = "footprint") -> list[float]:
    """The light field's lateral sampling period at each depth from its sample positions (µm, object space).

    A pixel with ray slope ``t`` samples depth ``z`` at ``x = z · t`` from its lenslet's axis; all
    lenslets together sample ``{L · p + z · t_u}``. The positions repeat with the pitch ``p``:

    - ``reach="footprint"``: the gap between one lenslet's cluster of samples and the next,
      ``max(p − |z| · (t_max − t_min), p / n_u)`` (``n_u`` the pixels with light): the lenslet
      pitch at ``z = 0``, shrinking linearly to the pixel pitch where one lenslet's samples span
      the pitch. This is where the light field samples coarsely; beyond it the samples of
      neighbouring lenslets interleave.
    - ``reach="gap"``: the largest gap between all sample positions modulo ``p`` (never below
      ``p / n_u``), which also counts the depths where the lenslets' samples fall on each other.
    """
    p = float(lenslet_pitch_um)
    t = sorted(float(v) for v in slopes)
    if not t:
        raise ValueError("no pixel ray inside the aperture: check the optics' NA, pitch and microlens focal length")
    if reach not in ("footprint", "gap"):
        raise ValueError(f"reach must be 'footprint' or 'gap', got {reach!r}")
    floor = p / len(t)
    out = []
    for z in depths_um:
        if reach == "footprint":
            out.append(max(p - abs(float(z)) * (t[-1] - t[0]), floor))
            continue
        x = sorted((float(z) * v) % p for v in t)
        gaps = [b - a for a, b in zip(x, x[1:])] + [x[0] + p - x[-1]]
        out.append(max(max(gaps), floor))
    return out


#: How :func:`widths_for_optics` models the sampling period: ``blur`` counts the lenslets a depth's
#: blur disc covers (:func:`sampling_period_um`, the first version); ``footprint`` and ``gap`` place
#: the pixels' samples (:func:`sample_gap_um`).
WIDTH_MODELS = ("blur", "footprint", "gap")


def widths_for_optics(optics, depths_um: Sequence[float], voxel_um: tuple[float, float],
                      model: str = "blur") -> list[tuple[float, float]]:
    """Filter widths ``ω = w(z) / voxel`` in voxels, ``(rows, columns)`` per depth, for simulated optics.

    ``optics`` is an :class:`lfdeconv.simulate.OpticsParams` (its lenslet pitch in the sample is
    ``period · voxel_pitch_um``); ``voxel_um`` is the reconstruction's lateral voxel ``(dy, dx)`` in µm;
    ``model`` one of :data:`WIDTH_MODELS` (docs/guides/quality.md compares them against ground truth).
    """
    per_pixel = optics.voxel_pitch_um
    pitch = 0.5 * (optics.period[0] * per_pixel[0] + optics.period[1] * per_pixel[1])
    if model == "blur":
        w = sampling_period_um(depths_um, pitch, optics.na, optics.immersion_index)
    elif model in ("footprint", "gap"):
        w = sample_gap_um(depths_um, pitch, pixel_ray_slopes(optics), reach=model)
    else:
        raise ValueError(f"model must be one of {list(WIDTH_MODELS)}, got {model!r}")
    return [(wz / voxel_um[0], wz / voxel_um[1]) for wz in w]


def lanczos_kernel(width: float, order: int = LANCZOS_ORDER, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """The 1-D Lanczos-windowed sinc of width ``width`` voxels (cutoff ``1 / (2 width)``), odd length, sum 1.

    ``width ≤ 1`` gives ``[1.]`` (no filtering).
    """
    if not width > 0 or not math.isfinite(width):
        raise ValueError(f"a filter width must be a positive number of voxels, got {width}")
    if width <= 1.0:
        return torch.ones(1, dtype=dtype)
    half = math.ceil(order * width) - 1  # |x| < a·ω
    x = torch.arange(-half, half + 1, dtype=torch.float64)
    h = torch.sinc(x / width) * torch.sinc(x / (order * width))
    return (h / h.sum()).to(dtype)


class DepthLowPass(nn.Module):
    """The per-depth separable low-pass of :mod:`lfdeconv.reconstruct.antialias` on volumes ``(B, n_z, V_y, V_x)``.

    Parameters
    ----------
    widths : per depth, ``ω`` in voxels as one number or ``(rows, columns)``; ``ω ≤ 1`` leaves the depth as is.
    order : the Lanczos order ``a``.
    """

    def __init__(self, widths: Sequence[float | tuple[float, float]], order: int = LANCZOS_ORDER) -> None:
        super().__init__()
        pairs = [(float(w), float(w)) if not isinstance(w, (tuple, list)) else (float(w[0]), float(w[1])) for w in widths]
        if not pairs:
            raise ValueError("widths: give one width per depth")
        self.widths = pairs
        self.order = int(order)
        self.register_buffer("kernel_y", self._stack([lanczos_kernel(w[0], order) for w in pairs]), persistent=False)
        self.register_buffer("kernel_x", self._stack([lanczos_kernel(w[1], order) for w in pairs]), persistent=False)
        self._norm: dict = {}

    @staticmethod
    def _stack(kernels: list[torch.Tensor]) -> torch.Tensor:
        L = max(k.numel() for k in kernels)
        out = torch.zeros(len(kernels), L, dtype=torch.float64)
        for z, k in enumerate(kernels):
            off = (L - k.numel()) // 2
            out[z, off : off + k.numel()] = k
        return out

    @property
    def n_z(self) -> int:
        return len(self.widths)

    @property
    def is_identity(self) -> bool:
        return self.kernel_y.shape[1] == 1 and self.kernel_x.shape[1] == 1

    def _convolve(self, x: torch.Tensor) -> torch.Tensor:
        n_z = self.n_z
        ky = self.kernel_y.to(x.dtype).view(n_z, 1, -1, 1)
        kx = self.kernel_x.to(x.dtype).view(n_z, 1, 1, -1)
        x = F.conv2d(x, ky, padding=(ky.shape[2] // 2, 0), groups=n_z)
        return F.conv2d(x, kx, padding=(0, kx.shape[3] // 2), groups=n_z)

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        """Filter ``volume`` ``([B,] n_z, V_y, V_x)``: normalized convolution per depth, clamped at 0."""
        batched = volume.ndim == 4
        v = volume if batched else volume[None]
        if v.ndim != 4 or v.shape[1] != self.n_z:
            raise ValueError(f"volume must be ([B,] {self.n_z}, V_y, V_x) for this filter, got {tuple(volume.shape)}")
        if self.is_identity:
            return volume
        key = (tuple(v.shape[-2:]), v.dtype, v.device)
        norm = self._norm.get(key)
        if norm is None:
            norm = self._convolve(torch.ones((1, self.n_z, *v.shape[-2:]), dtype=v.dtype, device=v.device))
            self._norm = {key: norm}
        out = (self._convolve(v) / norm).clamp(min=0)
        return out if batched else out[0]

    def extra_repr(self) -> str:
        return f"n_z={self.n_z}, order={self.order}, widths={[tuple(round(w, 3) for w in p) for p in self.widths]}"
