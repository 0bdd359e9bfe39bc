"""The lateral voxel grid: ``s`` voxels per lenslet on a sensor of ``N`` pixels per lenslet (per axis).

Convention (per axis; rows and columns are independent, hexagonal arrays included)
---------------------------------------------------------------------------------
Continuous pixel coordinates put the centre of pixel ``q`` at ``q``; the lenslet lattice starts at
pixel 0, so lenslet ``a`` covers pixels ``a·N … a·N + N − 1`` (the edges ``a·N − ½ … a·N + N − ½``).

* **Voxels.** Voxel ``v = a·s + m`` (lenslet ``a``, position ``m ∈ [0, s)`` within it) is the cell of
  width ``N/s`` pixels whose centre is at ``a·N + (m + ½)·N/s − ½``.
* **Voxel class.** ``m = v mod s``: voxels of one class sit at the same place under their lenslets,
  so they share one kernel. ``H`` has ``s`` classes per axis: ``H`` is ``(n_z, s_y, s_x, n_t, n_s)``.
* **Anchor pixel.** Voxel ``v`` is anchored at pixel ``P(v) = a·N + o(m)`` with
  ``o(m) = ⌊(2m + 1)·N / (2s)⌋``, the pixel that contains its centre (a centre on a pixel edge goes
  to the higher pixel). ``H[z, m_y, m_x]`` is centred on the anchor pixel: tap ``(c_t, c_s) =
  (n_t // 2, n_s // 2)`` lands on it. A simulated kernel images a point at the voxel's true centre,
  which lies within half a pixel of the anchor. For ``s ≤ N`` the anchors strictly increase.
* **Forward model.** ``f[Y, X] = b + Σ g[z, v_y, v_x] · H[z, v_y mod s_y, v_x mod s_x,
  Y − P_y(v_y) + c_t, X − P_x(v_x) + c_s]``.
* **Pixel anchors (the back projection).** Pixel ``q = b·N + u`` is anchored at voxel
  ``R(q) = b·s + r(u)`` with ``r(u) = ⌊(2u + 1)·s / (2N)⌋``, the voxel cell that contains its centre.
  ``Ht[z, u_y, u_x]`` is the back projection of one pixel of class ``u`` onto the voxel grid,
  centred on its anchor voxel: ``v[z, v_y, v_x] = Σ f[Y, X] · Ht[z, Y mod N_y, X mod N_x,
  v_y − R_y(Y) + c'_t, v_x − R_x(X) + c'_s]``. ``Ht`` is ``(n_z, N_y, N_x, n_t', n_s')`` with odd
  kernel sizes in voxels (:func:`lfdeconv.transpose.mapping.transpose_index` gives them).
* **Volume shape.** The volume holds every voxel whose anchor pixel lies in the image: an image
  of ``Y = q·N + ρ`` pixels (``0 ≤ ρ < N``) has ``q·s + #{m : o(m) < ρ}`` voxels.
  ``N/s`` need not be whole.

With ``s = N``: ``o(m) = r(m) = m``, so voxel ``v`` sits over pixel ``v``, the volume has the
image's shape and everything is the one-grid model of docs/theory.md#layout to #back-projection-with-ht, bit for bit.

Hexagonal arrays use the rectangular period ``N_y × N_x`` of their representative cell (two lenslet
rows; see :mod:`lfdeconv.simulate`); the grid has ``s_y × s_x`` voxels per cell with the same rules
per axis (:func:`hex_voxels` picks ``s_y`` for square voxels).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np


class GridAxis(NamedTuple):
    """One axis of the grid: ``period`` pixels (``N``) and ``voxels`` voxels (``s``) per lenslet."""

    period: int
    voxels: int

    @property
    def native(self) -> bool:
        """``s = N``: one voxel per pixel (the one-grid model)."""
        return self.period == self.voxels

    @property
    def voxel_size_px(self) -> float:
        """Voxel width in pixels, ``N / s``."""
        return self.period / self.voxels

    def voxel_anchors(self) -> np.ndarray:
        """``o(m) = ⌊(2m + 1)·N / (2s)⌋`` for ``m = 0 … s − 1``: the anchor pixel of each voxel class (int64)."""
        m = np.arange(self.voxels, dtype=np.int64)
        return (2 * m + 1) * self.period // (2 * self.voxels)

    def pixel_anchors(self) -> np.ndarray:
        """``r(u) = ⌊(2u + 1)·s / (2N)⌋`` for ``u = 0 … N − 1``: the anchor voxel of each pixel class (int64)."""
        u = np.arange(self.period, dtype=np.int64)
        return (2 * u + 1) * self.voxels // (2 * self.period)

    def n_voxels(self, n_pixels: int) -> int:
        """Voxels along this axis for an image of ``n_pixels``: those whose anchor lies in the image."""
        q, rho = divmod(int(n_pixels), self.period)
        return q * self.voxels + int((self.voxel_anchors() < rho).sum())

    def n_pixels(self, n_voxels: int) -> int:
        """The smallest image with exactly ``n_voxels`` voxels (the inverse of :meth:`n_voxels` on its range)."""
        if n_voxels <= 0:
            return 0
        q, m = divmod(int(n_voxels) - 1, self.voxels)  # the last voxel, v = V − 1, must be inside
        return q * self.period + int(self.voxel_anchors()[m]) + 1


def grid_axis(period: int, voxels: int | None = None, name: str = "voxels_per_lenslet") -> GridAxis:
    """Check ``1 ≤ s ≤ N`` (whole numbers) and return the axis; ``voxels=None`` means ``s = N``."""
    if isinstance(period, bool) or int(period) != period or period < 1:
        raise ValueError(f"the lenslet period must be a whole number of pixels ≥ 1, got {period!r}")
    if voxels is None:
        voxels = period
    if isinstance(voxels, bool) or not isinstance(voxels, (int, float, np.integer)) or int(voxels) != voxels:
        raise ValueError(f"{name} must be a whole number, got {voxels!r}")
    if not 1 <= int(voxels) <= int(period):
        raise ValueError(
            f"{name} = {voxels} is outside 1 … {period} (the lenslet is {period} pixels): a voxel grid finer "
            f"than the pixels adds nothing the sensor records; use at most {period}"
        )
    return GridAxis(int(period), int(voxels))


class VoxelGrid(NamedTuple):
    """Rows and columns of the lateral grid (see the module docstring for the convention)."""

    y: GridAxis
    x: GridAxis

    @property
    def native(self) -> bool:
        return self.y.native and self.x.native

    @property
    def period(self) -> tuple[int, int]:
        """Pixels per lenslet ``(N_y, N_x)``."""
        return (self.y.period, self.x.period)

    @property
    def voxels(self) -> tuple[int, int]:
        """Voxels per lenslet ``(s_y, s_x)``: ``H``'s class axes."""
        return (self.y.voxels, self.x.voxels)

    def volume_shape(self, image_shape: tuple[int, int]) -> tuple[int, int]:
        """Lateral volume shape ``(V_y, V_x)`` for an image ``(Y, X)``."""
        return (self.y.n_voxels(image_shape[-2]), self.x.n_voxels(image_shape[-1]))

    def image_shape(self, volume_shape: tuple[int, int]) -> tuple[int, int]:
        """The smallest image ``(Y, X)`` whose volume is ``(V_y, V_x)``."""
        return (self.y.n_pixels(volume_shape[-2]), self.x.n_pixels(volume_shape[-1]))


def voxel_grid(period: tuple[int, int], voxels: int | tuple[int, int] | None = None) -> VoxelGrid:
    """A checked :class:`VoxelGrid` for a lenslet ``period`` ``(N_y, N_x)`` and ``voxels`` ``s`` or ``(s_y, s_x)``."""
    if voxels is None or not isinstance(voxels, (tuple, list)):
        voxels = (voxels, voxels)
    return VoxelGrid(grid_axis(period[0], voxels[0], "voxels per lenslet (rows)"), grid_axis(period[1], voxels[1], "voxels per lenslet (columns)"))


def hex_voxels(period: tuple[int, int], voxels: int) -> tuple[int, int]:
    """``(s_y, s_x)`` for ``s`` voxels per lenslet column pitch on a hexagonal cell ``(N_y, N_x)``: square voxels.

    ``s_x = s`` and ``s_y = round(s · N_y / N_x)`` (clamped to ``1 … N_y``), so the voxel pitch is
    ``N_x / s`` pixels along both axes.
    """
    n_y, n_x = period
    s_y = int(round(voxels * n_y / n_x))
    return (max(1, min(n_y, s_y)), int(voxels))


def pixel_voxel_index(axis: GridAxis, n_pixels: int) -> np.ndarray:
    """For each pixel ``q`` of an axis of ``n_pixels``, its anchor voxel ``R(q) = ⌊q/N⌋·s + r(q mod N)`` (int64).

    ``R(q)`` can reach one past the last voxel of the volume (a pixel whose cell's anchor lies
    outside the image); callers clip it.
    """
    q = np.arange(int(n_pixels), dtype=np.int64)
    return (q // axis.period) * axis.voxels + axis.pixel_anchors()[q % axis.period]


def expand_to_pixels(volume, grid: VoxelGrid, image_shape: tuple[int, int]):
    """A coarse-grid volume ``(..., V_y, V_x)`` shown on the pixel grid ``(..., Y, X)``, for comparisons.

    Each pixel takes the value of the voxel whose cell holds its centre, divided by the cell's area
    ``(N_y/s_y)·(N_x/s_x)`` pixels, so that a voxel's total (the light of its cell) is spread evenly
    over the cell. Works on numpy arrays and torch tensors.
    """
    iy = np.minimum(pixel_voxel_index(grid.y, image_shape[0]), volume.shape[-2] - 1)
    ix = np.minimum(pixel_voxel_index(grid.x, image_shape[1]), volume.shape[-1] - 1)
    area = grid.y.voxel_size_px * grid.x.voxel_size_px
    if hasattr(volume, "index_select"):
        import torch

        out = volume.index_select(-2, torch.as_tensor(iy, device=volume.device))
        return out.index_select(-1, torch.as_tensor(ix, device=volume.device)) / area
    return volume[..., iy, :][..., :, ix] / area
