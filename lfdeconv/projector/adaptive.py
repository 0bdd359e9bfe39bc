"""A depth-adaptive lateral grid: groups of depths, each on its own ``s_k × s_k`` voxels per lenslet.

The light field samples a plane near the native focus only at the lenslet pitch, and finer away
from it (:func:`lfdeconv.simulate.voxel_rule.adaptive_voxels`), so the volume can be coarse there and
fine elsewhere. The depths are split into groups ``k``; group ``k`` holds its depths on the grid of
``s_k`` voxels per lenslet (:mod:`lfdeconv.core.voxel_grid`) with its own exact
:class:`~lfdeconv.projector.module.LightFieldProjector` ``H_k``. The model and its adjoint are::

    A g = gain · Σ_k H_k g_k            Aᵀ f = (H_1ᵀ (gain · f), …, H_Kᵀ (gain · f))

(``f = A g + b`` with the background ``b``), so each ``H_kᵀ`` stays the exact gather of the coarse
grid and ``Aᵀ`` is exactly the adjoint of ``A``.

The volume is **packed**: one flat tensor ``([B,] n)`` holding each group's ``(n_z_k, V_y_k, V_x_k)``
volume in C order, group after group (:meth:`AdaptiveGridProjector.pack`, :meth:`~AdaptiveGridProjector.unpack`;
``n`` follows from the image, :meth:`~AdaptiveGridProjector.volume_shape`). Richardson–Lucy and the
gradient method run on it as on any volume (every step they take is elementwise or a projection).
:meth:`~AdaptiveGridProjector.to_stack` shows it as a regular ``(n_z, V_y, V_x)`` stack on the finest grid.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch import nn

from lfdeconv.core.voxel_grid import GridAxis, VoxelGrid, pixel_voxel_index, voxel_grid
from lfdeconv.projector.module import Background, Gain, LightFieldProjector

__all__ = ["AdaptiveGridProjector", "adaptive_projector", "group_depths"]


def group_depths(voxels: Sequence[int | tuple[int, int]]) -> list[tuple[tuple[int, int], list[int]]]:
    """Depths with equal voxels per lenslet, as ``[((s_y, s_x), [depth indices]), ...]`` in order of first appearance.

    ``voxels[z]`` is ``s`` or ``(s_y, s_x)`` for depth ``z``; the groups partition ``range(len(voxels))``.
    """
    groups: dict[tuple[int, int], list[int]] = {}
    for z, s in enumerate(voxels):
        key = (int(s[0]), int(s[1])) if isinstance(s, (tuple, list)) else (int(s), int(s))
        groups.setdefault(key, []).append(z)
    return list(groups.items())


class AdaptiveGridProjector(nn.Module):
    """``f = gain · Σ_k H_k g_k + b`` over depth groups on their own lateral grids (module docstring).

    Parameters
    ----------
    projectors : one :class:`LightFieldProjector` per group, all with the same lenslet period
        ``(N_y, N_x)``, dtype and device, and without a background or gain of their own (they belong
        to the sum: give them here). Group ``k`` is on ``projectors[k].voxels_per_lenslet``.
    depths : per group, the indices of its depths in the full stack (``0 … n_z − 1``, each once);
        default: the groups' depths one after the other.
    background, gain : as :class:`LightFieldProjector`'s, applied once to the sum.

    Shapes
    ------
    packed volume ``([B,] n)`` ↔ image ``([B,] Y, X)``; ``n = Σ_k n_z_k · V_y_k · V_x_k`` for the image
    (:meth:`volume_shape`). :meth:`to_stack`: ``([B,] n_z, V_y, V_x)`` on the finest grid.
    """

    def __init__(self, projectors: Sequence[LightFieldProjector], depths: Sequence[Sequence[int]] | None = None, *,
                 background: Background = None, gain: Gain = None) -> None:
        super().__init__()
        projectors = list(projectors)
        if not projectors or not all(isinstance(p, LightFieldProjector) for p in projectors):
            raise TypeError("projectors: give one LightFieldProjector per depth group (at least one)")
        first = projectors[0]
        for k, p in enumerate(projectors):
            if p.period != first.period or p.dtype != first.dtype or p.device != first.device:
                raise ValueError(f"projector {k} has period {p.period}, {p.dtype} on {p.device} but projector 0 has "
                                 f"{first.period}, {first.dtype} on {first.device}; all groups share one sensor")
            if p.background is not None or p.gain is not None:
                raise ValueError(f"projector {k} has its own background or gain; give them to the AdaptiveGridProjector, "
                                 "which applies them once to the sum over groups")
        self.projectors = nn.ModuleList(projectors)
        sizes = [p.n_z for p in projectors]
        if depths is None:
            starts = np.cumsum([0] + sizes)
            depths = [list(range(int(a), int(b))) for a, b in zip(starts[:-1], starts[1:])]
        self.depths = [tuple(int(d) for d in group) for group in depths]
        if [len(g) for g in self.depths] != sizes:
            raise ValueError(f"depths: the groups hold {[len(g) for g in self.depths]} depths but the projectors model {sizes}")
        if sorted(d for g in self.depths for d in g) != list(range(sum(sizes))):
            raise ValueError(f"depths {self.depths}: each of the {sum(sizes)} depths 0 … {sum(sizes) - 1} must be in exactly one group")
        self._image_shapes: dict[int, tuple[int, int]] = {}
        # background and gain are validated and held by a projector built for that only (no PSF is copied)
        self._terms = LightFieldProjector(torch.ones(1, 1, 1, 1, 1, dtype=first.dtype, device=first.device))
        self.set_background(background)
        self.set_gain(gain)

    # -- configuration ---------------------------------------------------------------------------
    @property
    def n_z(self) -> int:
        """Depths over all groups."""
        return sum(len(g) for g in self.depths)

    @property
    def period(self) -> tuple[int, int]:
        """Pixels per lenslet ``(N_y, N_x)``."""
        return self.projectors[0].period

    @property
    def voxels_per_lenslet(self) -> list[tuple[int, int]]:
        """``(s_y, s_x)`` of each depth of the full stack."""
        out: list[tuple[int, int]] = [(0, 0)] * self.n_z
        for p, group in zip(self.projectors, self.depths):
            for d in group:
                out[d] = p.voxels_per_lenslet
        return out

    @property
    def finest_grid(self) -> VoxelGrid:
        """The grid of :meth:`to_stack`: per axis the most voxels per lenslet of any group."""
        s_y = max(p.voxels_per_lenslet[0] for p in self.projectors)
        s_x = max(p.voxels_per_lenslet[1] for p in self.projectors)
        return voxel_grid(self.period, (s_y, s_x))

    @property
    def dtype(self) -> torch.dtype:
        return self.projectors[0].dtype

    @property
    def device(self) -> torch.device:
        return self.projectors[0].device

    @property
    def psf_requires_grad(self) -> bool:
        return any(p.psf_requires_grad for p in self.projectors)

    @property
    def transpose_mode(self) -> str:
        modes = {p.transpose_mode for p in self.projectors}
        return modes.pop() if len(modes) == 1 else "mixed"

    @property
    def background(self) -> torch.Tensor | None:
        return self._terms.background

    @property
    def gain(self) -> torch.Tensor | None:
        return self._terms.gain

    def set_background(self, background: Background) -> None:
        """``b``: None, a nonnegative scalar or image ``(Y, X)`` (checked as :meth:`LightFieldProjector.set_background`)."""
        self._terms.set_background(background)

    def set_gain(self, gain: Gain) -> None:
        """The per-pixel gain (checked as :meth:`LightFieldProjector.set_gain`)."""
        self._terms.set_gain(gain)

    def check_image_shape(self, image_shape: tuple[int, ...] | torch.Size) -> None:
        """Check that the background and the gain fit an image ``(..., Y, X)``."""
        self._terms.check_image_shape(image_shape)

    def layout(self, image_shape: tuple[int, ...] | torch.Size) -> list[tuple[int, int, int]]:
        """Each group's volume ``(n_z_k, V_y_k, V_x_k)`` for an image ``(..., Y, X)``, in packing order."""
        return [p.volume_shape(image_shape) for p in self.projectors]

    def volume_shape(self, image_shape: tuple[int, ...] | torch.Size) -> tuple[int]:
        """The packed volume ``(n,)`` for an image ``(..., Y, X)``."""
        return (sum(int(np.prod(s)) for s in self.layout(image_shape)),)

    def image_shape(self, volume_shape: tuple[int, ...] | torch.Size) -> tuple[int, int]:
        """The image ``(Y, X)`` of a packed volume ``(..., n)``: that of an image background or gain that fits,
        else of the last image back projected to ``n`` voxels; else pass ``image_shape=`` to :meth:`forward_project`."""
        n = int(volume_shape[-1])
        for t in (self.background, self.gain):
            if t is not None and t.ndim == 2 and self.volume_shape(tuple(t.shape)) == (n,):
                return tuple(int(s) for s in t.shape)
        if n not in self._image_shapes:
            raise ValueError(f"a packed volume of {n} voxels: the image size is not known; pass image_shape=(Y, X)")
        return self._image_shapes[n]

    # -- packing ---------------------------------------------------------------------------------
    def pack(self, volumes: Sequence[torch.Tensor]) -> torch.Tensor:
        """Group volumes ``([B,] n_z_k, V_y_k, V_x_k)`` → packed ``([B,] n)``."""
        if len(volumes) != len(self.projectors):
            raise ValueError(f"pack: {len(volumes)} volumes for {len(self.projectors)} groups")
        batched = volumes[0].ndim == 4
        for k, v in enumerate(volumes):
            if v.ndim != (4 if batched else 3) or v.shape[-3] != self.projectors[k].n_z:
                raise ValueError(f"pack: group {k} must be ([B,] {self.projectors[k].n_z}, V_y, V_x), got {tuple(v.shape)}")
        return torch.cat([v.flatten(-3) for v in volumes], dim=-1)

    def unpack(self, packed: torch.Tensor, image_shape: tuple[int, int] | None = None) -> list[torch.Tensor]:
        """Packed ``([B,] n)`` → views ``([B,] n_z_k, V_y_k, V_x_k)`` per group, for an image ``image_shape``."""
        shape = self.image_shape(packed.shape) if image_shape is None else tuple(int(s) for s in image_shape[-2:])
        layout = self.layout(shape)
        sizes = [int(np.prod(s)) for s in layout]
        if packed.ndim not in (1, 2) or packed.shape[-1] != sum(sizes):
            raise ValueError(f"a packed volume for an image of {shape} is ([B,] {sum(sizes)}) (groups {layout}); "
                             f"got shape {tuple(packed.shape)}; make it with projector.volume_shape(image.shape)")
        return [part.view(*packed.shape[:-1], *s) for part, s in zip(torch.split(packed, sizes, dim=-1), layout)]

    def _stack_index(self, k: int, image_shape: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        """For each finest-grid row and column, the voxel of group ``k`` whose cell holds its centre."""
        fine, (_, V_y, V_x) = self.finest_grid, self.projectors[k].volume_shape(image_shape)
        s_y, s_x = self.projectors[k].voxels_per_lenslet
        F_y, F_x = fine.volume_shape(image_shape)
        iy = np.minimum(pixel_voxel_index(GridAxis(fine.y.voxels, s_y), F_y), V_y - 1)
        ix = np.minimum(pixel_voxel_index(GridAxis(fine.x.voxels, s_x), F_x), V_x - 1)
        return torch.as_tensor(iy, device=self.device), torch.as_tensor(ix, device=self.device)

    def to_stack(self, packed: torch.Tensor, image_shape: tuple[int, int] | None = None) -> torch.Tensor:
        """Packed ``([B,] n)`` → a regular stack ``([B,] n_z, F_y, F_x)`` on :attr:`finest_grid`.

        Box (nearest) replication: each finest-grid voxel takes the value of the coarse voxel whose
        cell holds its centre, times the area ratio ``(s_y s_x)_k / (s_y s_x)_finest``, so the stack is
        in finest-voxel units (light per finest voxel). Where ``s_k`` divides the finest ``s`` the
        stack holds each coarse voxel's light exactly; on the pixel grid (finest ``s = N``) it is
        :func:`lfdeconv.core.voxel_grid.expand_to_pixels`. The finest group's depths are copied as they are.
        """
        shape = self.image_shape(packed.shape) if image_shape is None else tuple(int(s) for s in image_shape[-2:])
        parts = self.unpack(packed, shape)
        fine = self.finest_grid
        out = packed.new_zeros((*packed.shape[:-1], self.n_z, *fine.volume_shape(shape)))
        for k, (part, group) in enumerate(zip(parts, self.depths)):
            s_y, s_x = self.projectors[k].voxels_per_lenslet
            if (s_y, s_x) == fine.voxels:
                out[..., list(group), :, :] = part
                continue
            iy, ix = self._stack_index(k, shape)
            ratio = (s_y * s_x) / (fine.y.voxels * fine.x.voxels)
            out[..., list(group), :, :] = part.index_select(-2, iy).index_select(-1, ix) * ratio
        return out

    def from_stack(self, stack: torch.Tensor, image_shape: tuple[int, int]) -> torch.Tensor:
        """A finest-grid stack ``([B,] n_z, F_y, F_x)`` → packed ``([B,] n)``: each coarse voxel gets the sum of the
        finest voxels whose centres its cell holds (the light of the cell), the transpose of :meth:`to_stack`'s replication."""
        shape = tuple(int(s) for s in image_shape[-2:])
        fine = self.finest_grid
        if stack.ndim not in (3, 4) or tuple(stack.shape[-3:]) != (self.n_z, *fine.volume_shape(shape)):
            raise ValueError(f"from_stack: the stack must be ([B,] {self.n_z}, {fine.volume_shape(shape)}) for an image of "
                             f"{shape}, got {tuple(stack.shape)}")
        parts = []
        for k, group in enumerate(self.depths):
            planes = stack[..., list(group), :, :]
            if self.projectors[k].voxels_per_lenslet == fine.voxels:
                parts.append(planes)
                continue
            iy, ix = self._stack_index(k, shape)
            _, V_y, V_x = self.projectors[k].volume_shape(shape)
            rows = planes.new_zeros((*planes.shape[:-2], V_y, planes.shape[-1])).index_add_(-2, iy, planes)
            parts.append(rows.new_zeros((*rows.shape[:-1], V_x)).index_add_(-1, ix, rows))
        return self.pack(parts)

    # -- operators -------------------------------------------------------------------------------
    def _check(self, x: torch.Tensor, kind: str, ndims: tuple[int, int]) -> None:
        if not isinstance(x, torch.Tensor) or not x.is_floating_point():
            raise TypeError(f"{kind} must be a floating-point torch.Tensor")
        if x.dtype != self.dtype or x.device != self.device:
            raise TypeError(f"{kind} is {x.dtype} on {x.device} but the projector is {self.dtype} on {self.device}; "
                            f"convert the {kind} or call projector.to(...)")
        if x.ndim not in ndims:
            raise ValueError(f"{kind} must have {' or '.join(map(str, ndims))} dimensions, got shape {tuple(x.shape)}")

    def forward_project(self, volume: torch.Tensor, image_shape: tuple[int, int] | None = None, *,
                        apply_gain: bool = True) -> torch.Tensor:
        """``gain · Σ_k H_k g_k``: packed ``([B,] n)`` → image ``([B,] Y, X)``; ``apply_gain=False``: the PSFs alone."""
        self._check(volume, "volume", (1, 2))
        shape = self.image_shape(volume.shape) if image_shape is None else tuple(int(s) for s in image_shape[-2:])
        out = None
        for p, part in zip(self.projectors, self.unpack(volume, shape)):
            image = p.forward_project(part, image_shape=shape, apply_gain=False)
            out = image if out is None else out + image
        if apply_gain and self.gain is not None:
            self.check_image_shape(out.shape)
            out = out * self.gain
        return out

    def back_project(self, image: torch.Tensor, *, apply_gain: bool = True) -> torch.Tensor:
        """The exact adjoint of :meth:`forward_project`, ``(H_kᵀ (gain · f))_k``: image ``([B,] Y, X)`` → packed ``([B,] n)``."""
        self._check(image, "image", (2, 3))
        if apply_gain and self.gain is not None:
            self.check_image_shape(image.shape)
            image = image * self.gain
        shape = tuple(int(s) for s in image.shape[-2:])
        self._image_shapes[self.volume_shape(shape)[0]] = shape
        return torch.cat([p.back_project(image, apply_gain=False).flatten(-3) for p in self.projectors], dim=-1)

    def forward(self, volume: torch.Tensor, image_shape: tuple[int, int] | None = None) -> torch.Tensor:
        """The model ``gain · Σ_k H_k g_k + b``: packed ``([B,] n)`` → expected image ``([B,] Y, X)``."""
        out = self.forward_project(volume, image_shape)
        self.check_image_shape(out.shape)
        return out if self.background is None else out + self.background

    def sensitivity(self, shape: tuple[int, int]) -> torch.Tensor:
        """``back_project(1)`` for an image of ``shape`` ``(Y, X)``: packed ``(n,)``."""
        return self.back_project(torch.ones(tuple(shape), dtype=self.dtype, device=self.device))

    @property
    def operator_tensors(self) -> tuple[torch.Tensor, ...]:
        """The tensors the projections read (every group's held PSF and weights, the gain): a cache of
        :meth:`sensitivity` is current while these are the same tensors at the same version."""
        held = tuple(t for p in self.projectors for t in p.operator_tensors)
        return held + ((self.gain,) if self.gain is not None else ())

    def extra_repr(self) -> str:
        groups = ", ".join(f"{p.voxels_per_lenslet[1]}: {list(d)}" for p, d in zip(self.projectors, self.depths))
        return f"n_z={self.n_z}, period={self.period}, voxels per lenslet by depths={{{groups}}}"


def adaptive_projector(psfs: Sequence[torch.Tensor], depths: Sequence[Sequence[int]], lenslet_period: tuple[int, int], *,
                       background: Background = None, gain: Gain = None, transpose_mode: str = "exact",
                       weights: str = "both") -> AdaptiveGridProjector:
    """An :class:`AdaptiveGridProjector` from one PSF per group, ``psfs[k]`` ``(n_z_k, s_y, s_x, n_t, n_s)`` for the
    depths ``depths[k]``, on a sensor of ``lenslet_period`` ``(N_y, N_x)`` pixels per lenslet."""
    projectors = [LightFieldProjector(H, lenslet_period=tuple(lenslet_period), transpose_mode=transpose_mode,
                                      weights=weights) for H in psfs]
    return AdaptiveGridProjector(projectors, depths, background=background, gain=gain)
