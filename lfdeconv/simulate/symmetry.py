"""Symmetries of the lenslet lattice that map voxel classes onto each other.

Around the origin lenslet's axis ``(c_y, c_x) = ((n_y − 1)/2, (n_x − 1)/2)`` (pixel units; a pixel
centre for odd periods, a pixel edge for even ones) the lattice is mirror-symmetric in rows and
columns. A square lattice with ``n_y = n_x`` is also symmetric
under transposition. A hexagonal lattice whose period rectangle has even ``n_y`` and ``n_x`` is
invariant under the half-period shift ``(n_y / 2, n_x / 2)``. The NIP field is radially symmetric
and free-space propagation is isotropic, so each symmetry maps the sensor pattern of one class to
that of another:

* row mirror ``a → (2·c_y − a) mod n_y = (n_y − 1 − a) mod n_y``: kernel flipped along its rows;
* column mirror ``b → (2·c_x − b) mod n_x``: kernel flipped along its columns;
* transposition ``(a, b) → (b, a)``: kernel transposed;
* half-period shift (hexagonal): kernel unchanged.

The kernels must have odd sizes centred on the voxel (``c_t = n_t // 2``), which holds here.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class ClassOp:
    """One symmetry: optional transposition, then row / column mirrors (and hex shift)."""

    transpose: bool = False
    flip_rows: bool = False
    flip_cols: bool = False
    shift_half: bool = False


def _doubled(centre: tuple[float, float]) -> tuple[int, int]:
    """``2·centre`` as integers; the mirror axis must lie on a pixel centre or a pixel edge."""
    doubled = tuple(int(round(2 * c)) for c in centre)
    if any(abs(2 * c - d) > 1e-9 for c, d in zip(centre, doubled)):
        raise ValueError(f"centre: {centre} is not on a pixel centre or pixel edge")
    return doubled  # type: ignore[return-value]


def apply_to_class(op: ClassOp, cls: tuple[int, int], period: tuple[int, int],
                   centre: tuple[float, float]) -> tuple[int, int]:
    """Image of class ``cls = (a, b)`` under ``op`` (mirrors about the axis ``centre``, pixels)."""
    n_y, n_x = period
    two_c = _doubled(centre)
    a, b = cls
    if op.transpose:
        a, b = b, a
    if op.flip_rows:
        a = (two_c[0] - a) % n_y
    if op.flip_cols:
        b = (two_c[1] - b) % n_x
    if op.shift_half:
        a, b = (a + n_y // 2) % n_y, (b + n_x // 2) % n_x
    return (a, b)


def apply_to_kernel(op: ClassOp, kernel: torch.Tensor) -> torch.Tensor:
    """Image of ``kernel`` (..., n_t, n_s) under ``op`` (transposition needs ``n_t = n_s``)."""
    if op.transpose:
        kernel = kernel.transpose(-2, -1)
    dims = [d for d, flag in ((-2, op.flip_rows), (-1, op.flip_cols)) if flag]
    return kernel.flip(dims) if dims else kernel


def symmetry_group(period: tuple[int, int], grid: str, square_pixels: bool) -> list[ClassOp]:
    """The class symmetries that hold for this lattice (always including the identity)."""
    n_y, n_x = period
    transposes = [False, True] if (grid == "square" and n_y == n_x and square_pixels) else [False]
    shifts = [False, True] if (grid == "hex" and n_y % 2 == 0 and n_x % 2 == 0) else [False]
    return [ClassOp(t, fr, fc, sh) for t, fr, fc, sh in
            itertools.product(transposes, [False, True], [False, True], shifts)]


def class_orbits(period: tuple[int, int], centre: tuple[float, float],
                 group: list[ClassOp]) -> dict[tuple[int, int], list[tuple[tuple[int, int], ClassOp]]]:
    """Representatives and how to reach every class from one.

    Returns
    -------
    ``{representative: [(class, op), ...]}`` such that ``H[class] = apply_to_kernel(op, H[rep])``;
    every class of the period cell appears exactly once.
    """
    n_y, n_x = period
    orbits: dict[tuple[int, int], list[tuple[tuple[int, int], ClassOp]]] = {}
    assigned: set[tuple[int, int]] = set()
    for a in range(n_y):
        for b in range(n_x):
            if (a, b) in assigned:
                continue
            members = []
            for op in group:
                image = apply_to_class(op, (a, b), period, centre)
                if image not in assigned:
                    assigned.add(image)
                    members.append((image, op))
            orbits[(a, b)] = members
    return orbits


def voxel_class_orbits(period: tuple[int, int], voxels: tuple[int, int],
                       group: list[ClassOp]) -> dict[tuple[int, int], list[tuple[tuple[int, int], ClassOp]]]:
    """:func:`class_orbits` for a grid of ``voxels = (s_y, s_x)`` voxels per ``period``-pixel lenslet.

    Voxel class ``m`` is centred at ``(m + ½)·N/s − ½`` pixels and its kernel on the anchor pixel
    ``o(m) = ⌊(2m + 1)·N/(2s)⌋`` (:mod:`lfdeconv.core.voxel_grid`). The mirror about the lenslet axis
    maps ``m → s − 1 − m`` and the anchors onto each other (``o(s−1−m) = N − 1 − o(m)``) unless the
    centre lies on a pixel edge (``(2m + 1)·N / (2s)`` whole): then the mirrored kernel would sit one
    pixel off, so such classes are not mirrored (they are computed). The half-period shift of even
    hexagonal cells needs even ``s`` too.
    """
    (n_y, n_x), (s_y, s_x) = period, voxels
    tie_y = [((2 * m + 1) * n_y) % (2 * s_y) == 0 for m in range(s_y)]
    tie_x = [((2 * m + 1) * n_x) % (2 * s_x) == 0 for m in range(s_x)]
    shift_ok = s_y % 2 == 0 and s_x % 2 == 0 and n_y % 2 == 0 and n_x % 2 == 0

    def image(op: ClassOp, a: int, b: int) -> tuple[int, int] | None:
        if op.transpose:
            if (n_y, s_y) != (n_x, s_x):
                return None
            a, b = b, a
        if op.flip_rows:
            if tie_y[a]:
                return None
            a = s_y - 1 - a
        if op.flip_cols:
            if tie_x[b]:
                return None
            b = s_x - 1 - b
        if op.shift_half:
            if not shift_ok:
                return None
            a, b = (a + s_y // 2) % s_y, (b + s_x // 2) % s_x
        return (a, b)

    orbits: dict[tuple[int, int], list[tuple[tuple[int, int], ClassOp]]] = {}
    assigned: set[tuple[int, int]] = set()
    for a in range(s_y):
        for b in range(s_x):
            if (a, b) in assigned:
                continue
            members = []
            for op in group:
                target = image(op, a, b)
                if target is not None and target not in assigned:
                    assigned.add(target)
                    members.append((target, op))
            orbits[(a, b)] = members
    return orbits
