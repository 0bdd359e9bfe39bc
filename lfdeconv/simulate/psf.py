"""Wave-optics light-field PSF (Broxton et al. 2013) in the layout of docs/theory.md#layout, computing only what is asked.

Chain, per requested depth:

1. NIP field of the point source from the Debye integral (:mod:`.debye`), centred on the voxel;
2. times the microlens array's phase (:mod:`.microlens`), placed for the voxel's class;
3. propagated to the sensor by the transfer-function method (:mod:`.propagate`);
4. intensity integrated over each sensor pixel;
5. cropped to the depth's support and stored in ``H[z, a, b]`` (``(n_z, n_y, n_x, n_t, n_s)``).

Conventions: voxel ``(y, x)`` lies over pixel ``(y, x)``; its class is ``(y mod n_y, x mod n_x)``;
the lattice starts at pixel 0, so the origin lenslet's cell is pixels ``0 … n − 1`` and its axis
is at ``((n_y − 1)/2, (n_x − 1)/2)`` (a pixel centre for odd periods, a pixel edge for even ones);
the kernel is centred on the voxel's own pixel. Depths are object-space offsets from the native
focal plane, ``z > 0`` farther from the objective. Intensities are in units of the emitted power
(an isotropic emitter of power 1), so each pattern sums to the fraction of the light that the
sensor collects.

Sampling rules and window sizes: :mod:`.sampling`; the per-class physics (steps 1–4):
:mod:`.patterns`. This module chooses the classes to compute (symmetry), each depth's support (a
cheap probe, then the kernels) and assembles ``H``.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence, Union

import torch
import torch.nn.functional as F

from lfdeconv.core.voxel_grid import VoxelGrid, hex_voxels, voxel_grid
from lfdeconv.simulate.debye import collected_fraction
from lfdeconv.simulate.params import OpticsParams, load_optics
from lfdeconv.simulate.patterns import DIFFERENTIABLE_PARAMETERS, Physics, class_patterns
from lfdeconv.simulate.sampling import (
    NYQUIST_FRACTION,
    check_simulation_memory,
    choose_oversampling,
    estimate_psf_size,
    guard_um,
    minimum_oversampling,
    predicted_support_radius_um,
    required_oversampling,
)
from lfdeconv.simulate.symmetry import ClassOp, apply_to_kernel, class_orbits, symmetry_group, voxel_class_orbits

__all__ = [
    "DIFFERENTIABLE_PARAMETERS", "NYQUIST_FRACTION", "PROBE_MARGIN_PX", "PROBE_MARGIN_REL", "SimulatedPSF",
    "minimum_oversampling", "predicted_support_radius_um", "required_oversampling", "simulate_psf",
]

_MAX_GROWTHS = 3

#: Margin of the kept box over the probe's support: the larger of this many pixels and this fraction.
PROBE_MARGIN_PX = 2
PROBE_MARGIN_REL = 0.0


@dataclass(frozen=True)
class SimulatedPSF:
    """A simulated light-field PSF and its bookkeeping.

    Attributes
    ----------
    H : (n_z, n_y, n_x, n_t, n_s) tensor, the layout of docs/theory.md#layout; power per pixel in units of emitted power.
    depths_um : the requested depths (object space, µm), one per ``H[z]``.
    supports : per depth, the ``(rows, cols)`` of its cropped kernel (odd), centred in ``(n_t, n_s)``.
    collected_fraction : (n_z, n_y, n_x) sum of each pattern (after cropping).
    collected_fraction_theory : ``(1 − cos α) / 2``, the fraction inside the aperture cone.
    cropped_energy : (n_z, n_y, n_x) power dropped by cropping to the support.
    truncated_energy : (n_z, n_y, n_x) power of the NIP field outside the simulated window
        (``theory − window sum``; diffraction tails that would land farther away).
    clamped_energy : (n_z, n_y, n_x) power removed by the optional relative clamp (zeros if none).
    pixel_um : effective pixel size ``(dy, dx)`` at the microlens focal plane.
    period : ``(n_y, n_x)`` in pixels.
    lenslet_centre_px : pixel of the period cell nearest the origin lenslet's axis (on it for odd
        periods); the axis itself is :attr:`lenslet_axis_px`.
    oversampling : field samples per pixel and axis.
    grid : ``"square"`` or ``"hex"``.
    computed_classes : classes that were simulated (the rest were mirrored / copied).
    optics : the parameters used.
    """

    H: torch.Tensor
    depths_um: tuple[float, ...]
    supports: tuple[tuple[int, int], ...]
    collected_fraction: torch.Tensor
    collected_fraction_theory: float
    cropped_energy: torch.Tensor
    truncated_energy: torch.Tensor
    clamped_energy: torch.Tensor
    pixel_um: tuple[float, float]
    period: tuple[int, int]
    lenslet_centre_px: tuple[int, int]
    oversampling: int
    grid: str
    computed_classes: int
    optics: OpticsParams = field(repr=False)
    voxels_per_lenslet: tuple[int, int] | None = None

    @property
    def voxel_grid(self) -> VoxelGrid:
        """The lateral grid: ``voxels_per_lenslet`` voxels per ``period``-pixel lenslet."""
        return voxel_grid(self.period, self.voxels_per_lenslet)

    @property
    def voxel_um(self) -> tuple[float, float]:
        """Lateral voxel size ``(dy, dx)`` in the sample, µm: the lenslet pitch in the sample over ``s``."""
        per_pixel = self.optics.voxel_pitch_um
        g = self.voxel_grid
        return (per_pixel[0] * g.y.voxel_size_px, per_pixel[1] * g.x.voxel_size_px)

    @property
    def lenslet_axis_px(self) -> tuple[float, float]:
        """The origin lenslet's axis in the period cell, ``((n_y − 1)/2, (n_x − 1)/2)`` pixels."""
        return ((self.period[0] - 1) / 2.0, (self.period[1] - 1) / 2.0)

    @property
    def kernel_shape(self) -> tuple[int, int]:
        """``(n_t, n_s)``."""
        return (int(self.H.shape[-2]), int(self.H.shape[-1]))

    def summary(self) -> str:
        """A few lines describing sizes, sampling and energy bookkeeping."""
        theory = self.collected_fraction_theory
        lines = [
            f"H {tuple(self.H.shape)} ({self.grid} grid, period {self.period}, oversampling {self.oversampling}, "
            f"{self.computed_classes} of {self.H.shape[1] * self.H.shape[2]} classes computed"
            + ("" if self.voxel_grid.native else f", {self.voxel_grid.voxels} voxels per lenslet") + ")",
            f"collected fraction: theory {theory:.5f}, patterns {float(self.collected_fraction.min()):.5f}"
            f"–{float(self.collected_fraction.max()):.5f}",
            f"largest loss per voxel / theory: cropping {float(self.cropped_energy.max()) / theory:.2e}, "
            f"window truncation {float(self.truncated_energy.max()) / theory:.2e}, "
            f"clamp {float(self.clamped_energy.max()) / theory:.2e}",
        ]
        for z, sup in zip(self.depths_um, self.supports):
            lines.append(f"  z = {z:+.2f} µm: support {sup[0]} × {sup[1]} px")
        return "\n".join(lines)



def _support(patterns: torch.Tensor, threshold: float) -> tuple[int, int]:
    """Half-sizes ``(r_t, r_s)`` of the centred box holding every value above ``threshold·max``."""
    peak = patterns.detach().amax()
    mask = patterns.detach() > threshold * peak
    rows = mask.flatten(0, -3).any(dim=0).any(dim=1).nonzero().flatten()
    cols = mask.flatten(0, -3).any(dim=0).any(dim=0).nonzero().flatten()
    w_t = (patterns.shape[-2] - 1) // 2
    w_s = (patterns.shape[-1] - 1) // 2
    if rows.numel() == 0:
        return (0, 0)
    r_t = int(max(w_t - int(rows.min()), int(rows.max()) - w_t))
    r_s = int(max(w_s - int(cols.min()), int(cols.max()) - w_s))
    return (r_t, r_s)


def _centre_crop(x: torch.Tensor, half: tuple[int, int]) -> torch.Tensor:
    w_t = (x.shape[-2] - 1) // 2
    w_s = (x.shape[-1] - 1) // 2
    r_t, r_s = half
    return x[..., w_t - r_t:w_t + r_t + 1, w_s - r_s:w_s + r_s + 1]



class _Simulation:
    """The choices one :func:`simulate_psf` call makes once for all depths.

    The voxel grid and the classes to compute (one per symmetry orbit), the guard band of the
    windows, the shared transfer functions, and the probe (the classes on the two lines through
    the lenslet centre at the minimum unaliased sampling, which decides each depth's box).
    """

    def __init__(self, optics: OpticsParams, physics: Physics, q: int, q_needed: int, dtype: torch.dtype,
                 device: torch.device | str | None, overrides: Mapping[str, torch.Tensor] | None,
                 use_symmetry: bool, voxels_per_lenslet: int | tuple[int, int] | None, max_chunk_elements: int) -> None:
        self.optics, self.physics, self.q, self.dtype, self.device = optics, physics, q, dtype, device
        self.max_chunk_elements = max_chunk_elements
        period = optics.period
        centre = optics.lenslet_centre_px
        dy, dx = optics.pixel_size_um
        if voxels_per_lenslet is not None and optics.grid == "hex" and not isinstance(voxels_per_lenslet, (tuple, list)):
            voxels_per_lenslet = hex_voxels(period, int(voxels_per_lenslet))
        grid = voxel_grid(period, voxels_per_lenslet)
        if use_symmetry and not physics.has_pitch_override:
            group = symmetry_group(period, optics.grid, square_pixels=math.isclose(dy, dx, rel_tol=1e-12))
        else:
            group = [ClassOp()]
        if grid.native:
            orbits = class_orbits(period, optics.lenslet_axis_px, group)
        else:
            orbits = voxel_class_orbits(period, grid.voxels, group)
            centre = (grid.y.voxels // 2, grid.x.voxels // 2)  # the voxel class nearest the lenslet axis
        self.grid, self.orbits, self.centre = grid, orbits, centre
        self.reps = list(orbits)
        self.anchors = (grid.y.voxel_anchors(), grid.x.voxel_anchors())
        self.offsets = tuple([(m + 0.5) * a.period / a.voxels - 0.5 - int(o[m]) for m in range(a.voxels)]
                             for a, o in zip(grid, self.anchors))
        # Guard band: the walk during propagation plus one lenslet period, so that the window's edge
        # (where the NIP field is cut) stays away from the kept pixels; H is then within 1e-4 (small
        # preset) to 1e-6 (lfm_10x_na03) of its peak of H on a much larger window
        # (test_window_truncation_is_below_1e_4_of_the_peak).
        nominal = physics.nominal
        self.guard = (math.ceil(guard_um(nominal) / dy) + 1 + period[0],
                      math.ceil(guard_um(nominal) / dx) + 1 + period[1])
        self.transfer_cache: dict = {}
        self.theory = collected_fraction(physics.na, physics.immersion_index)
        self.square = optics.grid == "square" and math.isclose(dy, dx, rel_tol=1e-12)
        # The probe: the representatives of the classes on the two lines through the lenslet centre
        # (these reach farthest: the row extent follows the class row, the column extent its column),
        # simulated at the minimum unaliased sampling (a quarter of the cost or less), in single
        # precision (it only decides the box; without overrides, whose gradients it does not need).
        self.probe_dtype = dtype if overrides else torch.float32
        self.probe_physics = physics if overrides else Physics(optics, None, self.probe_dtype, device)
        self.probe_classes = [rep for rep, members in orbits.items()
                              if any(c[0] == centre[0] or c[1] == centre[1] for c, _ in members)]
        self.q_probe = min(q, q_needed)
        # Lenslet images are separated by dark gaps: a support is trusted only when a whole period
        # beyond it (in the probe) is below the threshold, so no farther image can hide behind a gap.
        self.gap = (period[0], period[1])

    def compute(self, z: float, classes: Sequence[tuple[int, int]], box: tuple[int, int],
                probe: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """Patterns cropped to ``box`` (half-sizes) and the power on the whole window, per class;
        ``probe``: at the probe's sampling and precision."""
        if probe:
            phys, samples, real = self.probe_physics, self.q_probe, self.probe_dtype
        else:
            phys, samples, real = self.physics, self.q, self.dtype
        if self.grid.native:
            return class_patterns(phys, self.optics, z, classes, box, self.guard, samples, real, self.device,
                                  self.transfer_cache, self.max_chunk_elements)
        # one NIP field per sub-pixel offset of the voxel centres from their anchor pixels
        offsets, anchors = self.offsets, self.anchors
        groups: dict[tuple[float, float], list[int]] = {}
        for i, (a, b) in enumerate(classes):
            groups.setdefault((offsets[0][a], offsets[1][b]), []).append(i)
        parts: list[torch.Tensor | None] = [None] * len(classes)
        powers: list[torch.Tensor | None] = [None] * len(classes)
        for offset, members in groups.items():
            pixels = [(int(anchors[0][classes[i][0]]), int(anchors[1][classes[i][1]])) for i in members]
            out, power = class_patterns(phys, self.optics, z, pixels, box, self.guard, samples, real, self.device,
                                        self.transfer_cache, self.max_chunk_elements, offset_px=offset)
            for j, i in enumerate(members):
                parts[i], powers[i] = out[j], power[j]
        return torch.stack(parts, 0), torch.stack(powers, 0)  # type: ignore[arg-type]

    def per_class(self, values: torch.Tensor) -> torch.Tensor:
        """Spread one value per representative to ``(s_y, s_x)`` (``(n_y, n_x)`` on one grid)."""
        return _assemble(values[:, None, None], self.orbits, self.grid.voxels)[..., 0, 0]

    def probe_support(self, z: float, threshold: float) -> tuple[int, int]:
        """Half-sizes of depth ``z``'s support in the probe, on a box a whole gap larger."""
        dy, dx = self.optics.pixel_size_um
        gap = self.gap
        radius = predicted_support_radius_um(self.physics.nominal, z)
        # The geometric radius misses the faint diffraction tails by up to ~1.5x off focus (more
        # near focus): start there, the probe is cheap next to the kernels.
        probe_box = (math.ceil(1.5 * radius / dy) + gap[0], math.ceil(1.5 * radius / dx) + gap[1])
        for _ in range(_MAX_GROWTHS + 3):
            probe, _ = self.compute(z, self.probe_classes, probe_box, probe=True)
            probe_support = _support(probe, threshold)
            if probe_support[0] + gap[0] <= probe_box[0] and probe_support[1] + gap[1] <= probe_box[1]:
                break
            probe_box = (max(math.ceil(1.5 * probe_box[0]), probe_support[0] + gap[0] + 2),
                         max(math.ceil(1.5 * probe_box[1]), probe_support[1] + gap[1] + 2))
        return probe_support

    def grown_patterns(self, z: float, box: tuple[int, int],
                       threshold: float) -> tuple[torch.Tensor, torch.Tensor, tuple[int, int]]:
        """The representatives' patterns on ``box``, grown until the support stays inside it.

        Returns the patterns, their window power and the support (half-sizes). Warns (at the
        caller of :func:`simulate_psf`) when the support still reaches the window after the last growth.
        """
        gap = self.gap
        for attempt in range(_MAX_GROWTHS + 1):
            rep_patterns, rep_window = self.compute(z, self.reps, box)
            support = _support(rep_patterns, threshold)
            if support[0] < box[0] and support[1] < box[1]:
                break
            if attempt == _MAX_GROWTHS:
                warnings.warn(f"z = {z} µm: the support above the threshold still reaches the "
                              f"simulated window; the kernel is cut there", stacklevel=4)
                break
            box = (max(math.ceil(box[0] * 1.15), box[0] + gap[0]), max(math.ceil(box[1] * 1.15), box[1] + gap[1]))
        return rep_patterns, rep_window, support

    def depth(self, z: float, kernel_shape: tuple[int, int] | None,
              threshold: float) -> tuple[torch.Tensor, torch.Tensor, tuple[int, int]]:
        """The representatives' patterns of depth ``z`` cropped to its support, their window power, the support.

        ``kernel_shape`` (odd ``(n_t, n_s)``) fixes the support; otherwise the probe sizes the box.
        """
        if kernel_shape is not None:
            n_t, n_s = kernel_shape
            support = ((n_t - 1) // 2, (n_s - 1) // 2)
            rep_patterns, rep_window = self.compute(z, self.reps, support)
            return rep_patterns, rep_window, support
        probe_support = self.probe_support(z, threshold)
        # The other classes and the finer sampling reach at most a few pixels farther.
        box = tuple(s + max(PROBE_MARGIN_PX, math.ceil(PROBE_MARGIN_REL * s)) for s in probe_support)
        if self.square:
            box = (max(box), max(box))
        rep_patterns, rep_window, support = self.grown_patterns(z, box, threshold)
        if self.square:
            support = (max(support), max(support))
        return _centre_crop(rep_patterns, support), rep_window, support


def _requested_depths(depths_um: Sequence[float] | torch.Tensor) -> list[float]:
    """The depths as floats; ``ValueError`` when there are none."""
    depths = [float(z) for z in (depths_um.tolist() if isinstance(depths_um, torch.Tensor) else depths_um)]
    if not depths:
        raise ValueError("depths_um: at least one depth is needed")
    return depths


def _real_dtype(dtype: torch.dtype | str) -> torch.dtype:
    """``torch.float32`` or ``torch.float64`` (or their names); anything else is a ``ValueError``."""
    if isinstance(dtype, str):
        dtype = {"float32": torch.float32, "float64": torch.float64}.get(dtype.removeprefix("torch."), dtype)
    if dtype not in (torch.float32, torch.float64):
        raise ValueError(f"dtype: {dtype!r} must be torch.float32 or torch.float64 (or 'float32' / 'float64')")
    return dtype


def _kernel_shape(kernel_shape: tuple[int, int]) -> tuple[int, int]:
    """``(n_t, n_s)`` as ints; ``ValueError`` unless both are odd and positive."""
    n_t, n_s = (int(v) for v in kernel_shape)
    if n_t % 2 == 0 or n_s % 2 == 0 or n_t < 1 or n_s < 1:
        raise ValueError(f"kernel_shape: {kernel_shape} must be two odd positive sizes")
    return n_t, n_s


def _clamp(kernel: torch.Tensor, clamp_relative: float | None,
           window_sum: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``kernel`` with values below ``clamp_relative × max`` zeroed, and the power removed per class."""
    if clamp_relative is None:
        return kernel, torch.zeros_like(window_sum)
    keep = kernel.detach() >= clamp_relative * kernel.detach().amax()
    clamped_kernel = kernel * keep
    return clamped_kernel, (kernel - clamped_kernel).sum(dim=(-2, -1))


def _result(sim: _Simulation, depths: list[float], kernels: list[torch.Tensor], supports: list[tuple[int, int]],
            window_sums: list[torch.Tensor], clamped: list[torch.Tensor]) -> SimulatedPSF:
    """Pad every depth's kernel to the largest support, stack them into ``H`` and do the energy bookkeeping."""
    r_t = max(s[0] for s in supports)
    r_s = max(s[1] for s in supports)
    padded = [F.pad(k, (r_s - s[1], r_s - s[1], r_t - s[0], r_t - s[0])) for k, s in zip(kernels, supports)]
    H = torch.stack(padded, dim=0)
    window_sum = torch.stack(window_sums, dim=0)
    clamped_energy = torch.stack(clamped, dim=0)
    kernel_sum = H.sum(dim=(-2, -1))
    theory = sim.theory
    theory_f = float(theory.detach()) if isinstance(theory, torch.Tensor) else float(theory)
    optics = sim.optics
    dy, dx = optics.pixel_size_um
    return SimulatedPSF(
        H=H,
        depths_um=tuple(depths),
        supports=tuple((2 * s[0] + 1, 2 * s[1] + 1) for s in supports),
        collected_fraction=kernel_sum,
        collected_fraction_theory=theory_f,
        cropped_energy=(window_sum - kernel_sum - clamped_energy).detach(),
        truncated_energy=(theory_f - window_sum).detach(),
        clamped_energy=clamped_energy.detach(),
        pixel_um=(dy, dx),
        period=optics.period,
        lenslet_centre_px=sim.centre,
        oversampling=sim.q,
        grid=optics.grid,
        computed_classes=len(sim.reps),
        optics=optics,
        voxels_per_lenslet=sim.grid.voxels,
    )


def simulate_psf(
    optics: Union[OpticsParams, str, Mapping[str, Any]],
    depths_um: Sequence[float] | torch.Tensor,
    *,
    support_threshold: float = 1e-3,
    kernel_shape: tuple[int, int] | None = None,
    oversampling: int | None = None,
    allow_aliasing: bool = False,
    use_symmetry: bool = True,
    clamp_relative: float | None = None,
    overrides: Mapping[str, torch.Tensor] | None = None,
    dtype: torch.dtype | str = torch.float32,
    device: torch.device | str | None = None,
    max_chunk_elements: int = 1 << 22,
    voxels_per_lenslet: int | tuple[int, int] | None = None,
    on_depth: Callable[[int, int], None] | None = None,
) -> SimulatedPSF:
    """Simulate the wave-optics light-field PSF ``H`` for the requested depths.

    Parameters
    ----------
    optics : :class:`OpticsParams`, a preset name, a YAML path or a mapping.
    depths_um : (n_z,) object-space depths in µm (``z > 0`` farther from the objective); only these
        are computed, each on a window sized for its own blur.
    support_threshold : each depth's kernel is cropped to the centred box holding every value above
        ``support_threshold × (that depth's maximum)``; the dropped power is reported.
    kernel_shape : force ``(n_t, n_s)`` (odd) for every depth instead of cropping to the support.
    oversampling : field samples per pixel and axis; ``None`` picks :func:`required_oversampling`;
        values below :func:`minimum_oversampling` (aliased) raise ``ValueError``.
    allow_aliasing : accept an aliased ``oversampling`` (for comparisons only).
    use_symmetry : compute each symmetry orbit of classes once and mirror / copy the rest.
    clamp_relative : optionally zero values below ``clamp_relative × (depth maximum)``; the removed
        power is reported in ``clamped_energy``.
    overrides : tensors replacing optical parameters (names in :data:`DIFFERENTIABLE_PARAMETERS`)
        so that gradients flow to them; sampling and windows follow their current values.
    dtype : real dtype of the computation and of ``H``: ``float32`` (the default) or ``float64``
        (or their names). Single precision changes H by under 1e-5 of its peak (docs/benchmarks.md, "PSF
        simulation speed"; ``scripts/psf_precision.py``), far below the sampling's 1 %.
    device : torch device.
    max_chunk_elements : bound on complex samples held per FFT batch (memory).
    voxels_per_lenslet : ``s`` (or ``(s_y, s_x)``) voxels per lenslet and axis, ``1 ≤ s ≤ N``;
        ``None`` is one voxel per pixel. ``H`` then has ``s_y × s_x`` voxel classes, each imaging a
        point at its voxel's centre with the kernel centred on the anchor pixel
        (:mod:`lfdeconv.core.voxel_grid`); only those classes are computed (fewer still by symmetry).
        On a hexagonal cell one number gives square voxels (:func:`lfdeconv.core.voxel_grid.hex_voxels`).
    on_depth : called as ``on_depth(done, total)`` after each depth (for a progress bar).

    Before any depth is computed, a PSF whose estimated size (:func:`estimate_psf_size`) cannot
    fit in the available memory is refused (:class:`~lfdeconv.core.errors.UserError`).

    Returns
    -------
    SimulatedPSF

    Raises
    ------
    ValueError : ``oversampling`` too coarse, even ``kernel_shape``, or an unknown override.
    UserError : the PSF cannot fit in memory (:func:`check_simulation_memory`).
    """
    optics = load_optics(optics)
    depths = _requested_depths(depths_um)
    dtype = _real_dtype(dtype)
    physics = Physics(optics, overrides, dtype, device)
    q, q_needed = choose_oversampling(physics.nominal, oversampling, allow_aliasing)
    if kernel_shape is not None:
        kernel_shape = _kernel_shape(kernel_shape)
    estimate = estimate_psf_size(physics.nominal, depths, kernel_shape=kernel_shape,
                                 voxels_per_lenslet=voxels_per_lenslet, itemsize=dtype.itemsize)
    check_simulation_memory(estimate, device)
    sim = _Simulation(optics, physics, q, q_needed, dtype, device, overrides, use_symmetry, voxels_per_lenslet,
                      max_chunk_elements)
    kernels, supports, window_sums, clamped = [], [], [], []
    for z in depths:
        rep_patterns, rep_window, support = sim.depth(z, kernel_shape, support_threshold)
        window_sums.append(sim.per_class(rep_window))
        kernel, removed = _clamp(_assemble(rep_patterns, sim.orbits, sim.grid.voxels), clamp_relative, window_sums[-1])
        clamped.append(removed)
        kernels.append(kernel)
        supports.append(support)
        if on_depth is not None:
            on_depth(len(kernels), len(depths))
    return _result(sim, depths, kernels, supports, window_sums, clamped)


def _assemble(rep_patterns: torch.Tensor, orbits: dict[tuple[int, int], list[tuple[tuple[int, int], ClassOp]]],
              period: tuple[int, int]) -> torch.Tensor:
    """Fill ``(n_y, n_x, n_t, n_s)`` from the representatives' patterns through the symmetries."""
    n_y, n_x = period
    slots: list[torch.Tensor | None] = [None] * (n_y * n_x)
    for index, (rep, members) in enumerate(orbits.items()):
        for cls, op in members:
            slots[cls[0] * n_x + cls[1]] = apply_to_kernel(op, rep_patterns[index])
    return torch.stack(slots, dim=0).reshape(n_y, n_x, *rep_patterns.shape[-2:])  # type: ignore[arg-type]
