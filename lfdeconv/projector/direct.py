"""The definitions of docs/theory.md#the-forward-model to #back-projection-with-ht as explicit sums over voxels and pixels (slow references for tests)."""
from __future__ import annotations

import torch

from lfdeconv.core.voxel_grid import VoxelGrid, voxel_grid


def _direct_anchors(grid: VoxelGrid | None, n_classes: tuple[int, int], forward: bool):
    if grid is None:
        grid = voxel_grid(n_classes)
    if forward:
        return grid, [(a.period, a.voxels, a.voxel_anchors()) for a in grid]
    return grid, [(a.voxels, a.period, a.pixel_anchors()) for a in grid]


def forward_project_direct(
    volume: torch.Tensor, H: torch.Tensor, *, grid: VoxelGrid | None = None, image_shape: tuple[int, int] | None = None
) -> torch.Tensor:
    """The definition of docs/theory.md#the-forward-model as an explicit sum over voxels (slow; a reference for tests).

    ``volume`` ``(n_z, V_y, V_x)``, ``H`` ``(n_z, s_y, s_x, n_t, n_s)`` → image ``(Y, X)``: voxel
    ``v`` adds ``g[v] · H[v mod s]`` with the kernel centre on its anchor pixel ``P(v)``
    (:mod:`lfdeconv.core.voxel_grid`; on one grid ``P(v) = v``).
    """
    n_z, V_y, V_x = volume.shape
    _, n_y, n_x, n_t, n_s = H.shape
    grid, ((Ny, sy, oy), (Nx, sx, ox)) = _direct_anchors(grid, (n_y, n_x), True)
    Y, X = grid.image_shape((V_y, V_x)) if image_shape is None else image_shape
    c_t, c_s = n_t // 2, n_s // 2
    image = volume.new_zeros(max(Y, Ny * -(-V_y // sy)) + 2 * n_t, max(X, Nx * -(-V_x // sx)) + 2 * n_s)  # canvas with margins
    for z in range(n_z):
        for y in range(V_y):
            py = (y // sy) * Ny + int(oy[y % sy])
            for x in range(V_x):
                px = (x // sx) * Nx + int(ox[x % sx])
                # kernel tap (j, i) lands on pixel (P_y + j − c_t, P_x + i − c_s), canvas offset n_t, n_s
                image[py + n_t - c_t : py + 2 * n_t - c_t, px + n_s - c_s : px + 2 * n_s - c_s] += volume[z, y, x] * H[z, y % sy, x % sx]
    return image[n_t : n_t + Y, n_s : n_s + X]


def back_project_direct(
    image: torch.Tensor, Ht: torch.Tensor, *, grid: VoxelGrid | None = None, volume_shape: tuple[int, int] | None = None
) -> torch.Tensor:
    """The definition of docs/theory.md#back-projection-with-ht as an explicit sum over pixels (slow; a reference for tests).

    ``image`` ``(Y, X)``, ``Ht`` ``(n_z, N_y, N_x, n_t', n_s')`` → volume ``(n_z, V_y, V_x)``: pixel
    ``q`` adds ``f[q] · Ht[q mod N]`` with the kernel centre on its anchor voxel ``R(q)``.
    """
    Y, X = image.shape
    n_z, n_y, n_x, n_t, n_s = Ht.shape
    grid, ((sy, Ny, ry), (sx, Nx, rx)) = _direct_anchors(grid, (n_y, n_x), False)
    V_y, V_x = grid.volume_shape((Y, X)) if volume_shape is None else volume_shape
    c_t, c_s = n_t // 2, n_s // 2
    volume = image.new_zeros(n_z, max(V_y, sy * -(-Y // Ny)) + 2 * n_t, max(V_x, sx * -(-X // Nx)) + 2 * n_s)
    for yy in range(Y):
        qy = (yy // Ny) * sy + int(ry[yy % Ny])
        for xx in range(X):
            qx = (xx // Nx) * sx + int(rx[xx % Nx])
            volume[:, qy + n_t - c_t : qy + 2 * n_t - c_t, qx + n_s - c_s : qx + 2 * n_s - c_s] += image[yy, xx] * Ht[:, yy % Ny, xx % Nx]
    return volume[:, n_t : n_t + V_y, n_s : n_s + V_x]
