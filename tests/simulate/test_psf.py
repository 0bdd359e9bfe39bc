"""Physics and bookkeeping tests of the wave-optics light-field PSF simulator (small presets)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy import integrate, special

from lfdeconv import LightFieldProjector
from lfdeconv.config.schema import ConfigError
from lfdeconv.simulate import (
    PRESETS,
    OpticsParams,
    load_optics,
    minimum_oversampling,
    required_oversampling,
)
from lfdeconv.simulate import simulate_psf as _simulate_psf
from lfdeconv.simulate.debye import collected_fraction, debye_radial_field, pupil_power_integral


def simulate_psf(*args, **kwargs):
    """The simulator in double precision (these tests check identities to rounding); the
    float32 default is tested on its own."""
    kwargs.setdefault("dtype", torch.float64)
    return _simulate_psf(*args, **kwargs)


@pytest.fixture(scope="module")
def small() -> OpticsParams:
    return load_optics("small")


@pytest.fixture(scope="module")
def small_hex() -> OpticsParams:
    return load_optics("small_hex")


def lenslet_energies(kernel: torch.Tensor, period: int, rings: int) -> torch.Tensor:
    """Energy behind each lenslet for the lenslet-centre class, kernel of size period·(2·rings+1)."""
    n = 2 * rings + 1
    return kernel.reshape(n, period, n, period).sum(dim=(1, 3))


# --------------------------------------------------------------------------- configs
def test_presets_load_and_have_documented_geometry():
    for name in PRESETS:
        optics = load_optics(name)
        assert optics.period[0] >= 2 and optics.period[1] >= 2
    lfm = load_optics("lfm_10x_na03")
    assert (lfm.magnification, lfm.na, lfm.pitch_um, lfm.pixel_um, lfm.wavelength_um) == (10, 0.3, 125, 6.5, 0.525)
    assert lfm.f_microlens_um / lfm.pitch_um == pytest.approx(15.0)
    assert lfm.period == (15, 15)
    assert load_optics("hex").period == (26, 15)
    assert load_optics("small_hex").period == (14, 8)


def test_load_optics_accepts_mapping_and_file(tmp_path, small):
    mapping = {"magnification": 20, "na": 0.5, "immersion_index": 1.33, "wavelength_um": 0.525,
               "pitch_um": 45.5, "f_microlens_um": 910, "pixel_um": 6.5}
    assert load_optics(mapping) == small
    path = tmp_path / "optics.yaml"
    path.write_text("optics:\n" + "".join(f"  {k}: {v}\n" for k, v in mapping.items()))
    assert load_optics(path) == small


@pytest.mark.parametrize("changes, key", [
    ({"na": 1.6}, "na"),
    ({"na": 1.0, "immersion_index": 1.0}, "na"),
    ({"pitch_um": 47.0}, "pitch_um"),
    ({"pixel_um": -1.0}, "pixel_um"),
    ({"grid": "triangular"}, "grid"),
    ({"nonsense_um": 1.0}, "nonsense_um"),
    ({"na": "big"}, "na"),
])
def test_bad_optics_name_the_parameter(changes, key):
    mapping = {"magnification": 20, "na": 0.5, "immersion_index": 1.33, "wavelength_um": 0.525,
               "pitch_um": 45.5, "f_microlens_um": 910, "pixel_um": 6.5, **changes}
    with pytest.raises(ConfigError, match=key):
        load_optics(mapping)


def test_na_message_names_immersion_index():
    with pytest.raises(ConfigError, match=r"na: 1.6 must be below the immersion index n=1.0"):
        OpticsParams(magnification=10, na=1.6, wavelength_um=0.5, pitch_um=100, f_microlens_um=1000, pixel_um=10)


def test_forced_coarse_sampling_is_refused(small):
    needed = minimum_oversampling(small)
    assert needed >= 2 and required_oversampling(small) >= needed
    with pytest.raises(ValueError, match="oversampling"):
        simulate_psf(small, [0.0], oversampling=needed - 1)


# --------------------------------------------------------------------------- Debye integral
def test_debye_matches_independent_radial_quadrature():
    na, n, lam, mag = 0.5, 1.33, 0.525, 20.0
    radii = torch.tensor([0.0, 3.3, 17.0, 60.0, 151.0], dtype=torch.float64)
    depths = torch.tensor([0.0, -6.0, 11.0], dtype=torch.float64)
    field, _ = debye_radial_field(radii, depths, na=na, magnification=mag, wavelength_um=lam, immersion_index=n)
    beta = 2 * math.pi * na / (lam * mag)
    k0n = 2 * math.pi * n / lam
    norm = beta * math.sqrt(collected_fraction(na, n) / (2 * math.pi * pupil_power_integral(na, n, "aplanatic")))
    # Independent: adaptive quadrature over the angle θ with Broxton's √cos θ weight.
    alpha = math.asin(na / n)
    for iz, z in enumerate(depths.tolist()):
        for ir, rho in enumerate(radii.tolist()):
            def integrand(theta, part):
                value = (math.sqrt(math.cos(theta)) * np.exp(1j * k0n * z * (1 - math.cos(theta)) * -1)
                         * special.j0(2 * math.pi / lam * rho / mag * n * math.sin(theta)) * math.sin(theta))
                return value.real if part == 0 else value.imag
            ref = sum(integrate.quad(integrand, 0, alpha, args=(p,), limit=400, epsabs=1e-14)[0] * (1j ** p)
                      for p in (0, 1))
            ref *= norm * n ** 2 / na ** 2  # ds·s = cos θ dθ sin θ / sin²α, a = cos^(-1/2)
            # torch.special.bessel_j0 itself is accurate to about 1e-8 (absolute) near x = 5.
            assert abs(complex(field[iz, ir]) - ref) < 1e-6 * abs(field[iz]).max()


def test_nip_field_carries_the_aperture_solid_angle():
    na, n = 0.5, 1.33
    radius = 400.0
    r = torch.linspace(0, radius, 8001, dtype=torch.float64)
    field, _ = debye_radial_field(r, torch.tensor([0.0, 8.0]), na=na, magnification=20.0, wavelength_um=0.525,
                                  immersion_index=n)
    power = torch.trapezoid(field.abs() ** 2 * 2 * math.pi * r, r, dim=1)
    eta = collected_fraction(na, n)
    beta = 2 * math.pi * na / (0.525 * 20.0)
    tail = 2 / (math.pi * beta * radius)  # Airy energy outside radius, asymptotically
    assert eta == pytest.approx((1 - math.cos(math.asin(na / n))) / 2)
    assert torch.all(power < eta)
    assert torch.all(power > eta * (1 - 2 * tail))


# --------------------------------------------------------------------------- sensor patterns
def test_in_focus_point_on_lenslet_axis_stays_under_that_lenslet(small):
    n = small.period[0]
    psf = simulate_psf(small, [0.0], kernel_shape=(3 * n, 3 * n))
    c = small.lenslet_centre_px
    kernel = psf.H[0, c[0], c[1]]
    energy = lenslet_energies(kernel, n, 1)
    assert energy[1, 1] / energy.sum() > 0.85
    idx = torch.arange(3 * n, dtype=torch.float64) - (3 * n) // 2
    rows, cols = kernel.sum(1), kernel.sum(0)
    assert abs(float((rows * idx).sum() / rows.sum())) < 0.02
    assert abs(float((cols * idx).sum() / cols.sum())) < 0.02


def _edge_voxel_centroid(optics: OpticsParams, **kwargs) -> float:
    """Column centroid (relative to the voxel) of the light under the lenslet of an edge voxel."""
    n = optics.period[1]
    c = optics.lenslet_centre_px
    psf = simulate_psf(optics, [0.0], kernel_shape=(3 * n, 3 * n), **kwargs)
    kernel = psf.H[0, c[0], 0]          # voxel at column 0, lenslet axis at column c[1]
    k = (3 * n) // 2
    cell = kernel[k - n // 2:k + n // 2 + 1, k:k + n]
    weights = cell.sum(0)
    return float((weights * torch.arange(n, dtype=weights.dtype)).sum() / weights.sum())


def test_in_focus_edge_voxel_lands_on_lenslet_axis_not_near_voxel(small):
    # A strong lenslet (f/10 at 10x) needs 3 samples per pixel; sampling at the pixel pitch aliases.
    optics = small.replace(f_microlens_um=455.0, magnification=10.0)
    axis = optics.lenslet_centre_px[1]
    good = _edge_voxel_centroid(optics)
    assert good > 0.75 * axis
    aliased = _edge_voxel_centroid(optics, oversampling=1, allow_aliasing=True)
    assert aliased < 0.5 * axis  # the failure mode the automatic sampling prevents


def _projected_point(optics: OpticsParams, voxel: tuple[int, int], shape: tuple[int, int],
                     kernel: int) -> tuple[torch.Tensor, OpticsParams]:
    """Image of an in-focus point at ``voxel``, through :class:`LightFieldProjector` and the simulated H."""
    psf = simulate_psf(optics, [0.0], kernel_shape=(kernel, kernel))
    projector = LightFieldProjector(psf.H)
    volume = torch.zeros(1, *shape, dtype=psf.H.dtype)
    volume[0, voxel[0], voxel[1]] = 1.0
    return projector.forward_project(volume, apply_gain=False), psf


@pytest.mark.parametrize("case, voxel", [
    ("small", (10, 17)),            # odd period 7: the voxel is on lenslet (1, 2)'s axis
    ("square_even", (12, 20)),      # period 8: lenslet (1, 2)'s axis is at (11.5, 19.5)
    ("square_even", (11, 19)),
    ("small_hex", (21, 20)),        # period 14 x 8: lenslet A of rectangle (1, 2) at (20.5, 19.5)
    ("small_hex", (20, 19)),
])
def test_projector_images_in_focus_point_under_its_lenslet(case, voxel):
    """End to end: simulate_psf's H in LightFieldProjector, point in focus near a lenslet axis.

    The lattice starts at pixel 0 (docs/theory.md#layout), so the lenslet over voxel ``(y, x)`` covers pixels
    ``k·n … k·n + n − 1`` with ``k = y // n``; in focus, the light fills that lenslet's cell and is
    centred on its axis ``k·n + (n − 1)/2`` (the pupil image), for odd and even periods alike.
    """
    optics = (load_optics("small").replace(pitch_um=52.0, f_microlens_um=1040.0) if case == "square_even"
              else load_optics(case))
    n_y, n_x = optics.period
    shape = (3 * n_y, 5 * n_x)
    image, psf = _projected_point(optics, voxel, shape, 2 * max(n_y, n_x) + 1)
    assert psf.lenslet_axis_px == optics.lenslet_axis_px == ((n_y - 1) / 2, (n_x - 1) / 2)
    total = image.sum()
    # The projector conserves the voxel's collected light (the kernel lies inside the image).
    a, b = voxel[0] % n_y, voxel[1] % n_x
    assert float(total) == pytest.approx(float(psf.collected_fraction[0, a, b]), rel=1e-10)
    k_y, k_x = voxel[0] // n_y, voxel[1] // n_x
    axis = (k_y * n_y + (n_y - 1) / 2, k_x * n_x + (n_x - 1) / 2)
    rows = torch.arange(shape[0], dtype=image.dtype)
    cols = torch.arange(shape[1], dtype=image.dtype)
    centroid = (float((image.sum(1) * rows).sum() / total), float((image.sum(0) * cols).sum() / total))
    # The half-pixel lenslet offset of the old even-period convention moved this by 0.5 px.
    assert abs(centroid[0] - axis[0]) < 0.15 and abs(centroid[1] - axis[1]) < 0.15, (centroid, axis)
    cell = image[k_y * n_y:(k_y + 1) * n_y, k_x * n_x:(k_x + 1) * n_x].sum() / total
    assert float(cell) > 0.9


def test_defocus_spreads_light_over_a_disc_growing_with_depth_and_na(small):
    n, rings = small.period[0], 4
    c = small.lenslet_centre_px
    pitch = small.pitch_um
    idx = torch.arange(-rings, rings + 1, dtype=torch.float64) * pitch
    r2 = idx[:, None] ** 2 + idx[None, :] ** 2
    radii = {}
    for na in (0.3, 0.5):
        optics = small.replace(na=na)
        depths = [8.0, 16.0, -16.0]
        psf = simulate_psf(optics, depths, kernel_shape=(n * (2 * rings + 1),) * 2)
        tan_a = na / math.sqrt(optics.immersion_index ** 2 - na ** 2)
        for iz, z in enumerate(depths):
            energy = lenslet_energies(psf.H[iz, c[0], c[1]], n, rings)
            disc = math.sqrt(2 * float((energy * r2).sum() / energy.sum()))  # uniform disc: √2·rms
            geometric = optics.magnification * abs(z) * tan_a
            assert abs(disc - geometric) < 0.75 * pitch, (na, z, disc, geometric)
            radii[na, z] = disc
    assert radii[0.5, 8.0] < radii[0.5, 16.0]
    assert radii[0.3, 16.0] < radii[0.5, 16.0]


def test_collected_fraction_matches_solid_angle(small):
    psf = simulate_psf(small, [-4.0, 0.0, 4.0])
    theory = psf.collected_fraction_theory
    assert theory == pytest.approx(collected_fraction(small.na, small.immersion_index))
    assert theory < 1
    total = psf.collected_fraction
    assert torch.all(total < theory)
    # Stated tolerance: 3 % (diffraction tails outside the kernel and window).
    assert torch.all(total > 0.97 * theory)
    bookkeeping = total + psf.cropped_energy + psf.truncated_energy + psf.clamped_energy
    assert torch.allclose(bookkeeping, torch.full_like(total, theory), rtol=1e-10)
    assert torch.all(psf.truncated_energy > 0) and torch.all(psf.cropped_energy >= 0)


def test_refinement_changes_patterns_by_under_one_percent(small):
    q = required_oversampling(small)
    depths = [-6.0, 0.0, 6.0]
    base = simulate_psf(small, depths, kernel_shape=(35, 35)).H
    fine = simulate_psf(small, depths, kernel_shape=(35, 35), oversampling=2 * q).H
    change = float((base - fine).norm() / fine.norm())
    assert change < 0.01
    aliased = simulate_psf(small, depths, kernel_shape=(35, 35), oversampling=1, allow_aliasing=True).H
    assert float((aliased - fine).norm() / fine.norm()) > 3 * change


@pytest.mark.parametrize("preset", ["small", "small_hex", "square_even"])
def test_symmetry_shortcut_equals_direct_computation(preset):
    optics = (load_optics("small").replace(pitch_um=52.0, f_microlens_um=1040.0) if preset == "square_even"
              else load_optics(preset))
    depths = [-5.0, 3.0]
    fast = simulate_psf(optics, depths, kernel_shape=(31, 31))
    direct = simulate_psf(optics, depths, kernel_shape=(31, 31), use_symmetry=False)
    n_classes = optics.period[0] * optics.period[1]
    assert fast.computed_classes < n_classes // 3 and direct.computed_classes == n_classes
    scale = float(direct.H.abs().max())
    assert torch.allclose(fast.H, direct.H, rtol=0, atol=1e-11 * scale)


def test_shared_axis_fft_equals_plain_2d_fft(small, monkeypatch):
    """The square-grid path that shares one FFT axis between classes gives the plain path's H."""
    from lfdeconv.simulate import patterns

    depths = [-5.0, 0.0, 4.0]
    fast = simulate_psf(small, depths, support_threshold=1e-2)
    monkeypatch.setattr(patterns, "FACTORIZE_SQUARE", False)
    plain = simulate_psf(small, depths, support_threshold=1e-2)
    assert fast.supports == plain.supports
    assert torch.allclose(fast.H, plain.H, rtol=0, atol=1e-13 * float(plain.H.max()))
    # Both groupings (shared along rows and along columns), class order kept.
    physics = patterns.Physics(small, None, torch.float64, None)
    for classes in ([(0, 0), (0, 3), (0, 5), (2, 3)], [(0, 1), (3, 1), (5, 1), (4, 6)]):
        args = (physics, small, 2.0, classes, (9, 11), (4, 3), 3, torch.float64, None)
        monkeypatch.setattr(patterns, "FACTORIZE_SQUARE", True)
        a, power_a = patterns.class_patterns(*args, {}, 1 << 22)
        monkeypatch.setattr(patterns, "FACTORIZE_SQUARE", False)
        b, power_b = patterns.class_patterns(*args, {}, 1 << 22)
        assert a.shape == b.shape == (4, 19, 23)
        assert torch.allclose(a, b, rtol=0, atol=1e-13 * float(b.max()))
        assert torch.allclose(power_a, power_b, rtol=1e-12)


@pytest.mark.parametrize("preset", ["small", "small_hex"])
def test_window_size_choice_changes_only_the_faint_tails(preset, monkeypatch):
    """The FFT length only adds guard samples beyond kernel + guard: other fast sizes (here any
    7-smooth length) give the same supports, and H within the window-truncation level."""
    from lfdeconv.simulate import sampling

    depths = [-5.0, 0.0, 6.0]
    dense = simulate_psf(preset, depths, support_threshold=1e-2)
    monkeypatch.setattr(sampling, "FFT_PRIMES", (2, 3, 5, 7))
    monkeypatch.setattr(sampling, "FFT_MULTIPLE", 1)
    sparse = simulate_psf(preset, depths, support_threshold=1e-2)
    assert dense.supports == sparse.supports
    assert torch.allclose(dense.H, sparse.H, rtol=0, atol=1e-4 * float(sparse.H.max()))
    assert torch.allclose(dense.collected_fraction, sparse.collected_fraction, rtol=1e-4)


@pytest.mark.parametrize("q", [1, 2, 3, 4])
def test_pixel_integration_matches_explicit_euler_maclaurin(q):
    """pixel_intensity against a loop over pixels: midpoint sum + δ²/24·[f'] at each edge."""
    from lfdeconv.simulate.propagate import pixel_intensity

    gen = torch.Generator().manual_seed(q)
    p_y, p_x = 3, 4
    field = torch.complex(torch.randn(2, p_y * q, p_x * q, generator=gen, dtype=torch.float64),
                          torch.randn(2, p_y * q, p_x * q, generator=gen, dtype=torch.float64))
    intensity = (field.abs() ** 2).numpy()
    padded = np.pad(intensity, ((0, 0), (1, 1), (1, 1)))        # zero beyond the array
    expected = np.zeros((2, p_y, p_x))
    for b in range(2):
        for i in range(p_y):
            for j in range(p_x):
                r0, r1, c0, c1 = i * q + 1, (i + 1) * q + 1, j * q + 1, (j + 1) * q + 1   # in padded
                block = padded[b, r0:r1, c0:c1]
                dy = (padded[b, r1, c0:c1] - padded[b, r1 - 1, c0:c1]) - (padded[b, r0, c0:c1] - padded[b, r0 - 1, c0:c1])
                dx = (padded[b, r0:r1, c1] - padded[b, r0:r1, c1 - 1]) - (padded[b, r0:r1, c0] - padded[b, r0:r1, c0 - 1])
                expected[b, i, j] = block.sum() + dy.sum() / 24 + dx.sum() / 24
    got = pixel_intensity(field, q, 0.7)
    assert np.allclose(got.numpy(), 0.7 * expected, rtol=1e-13, atol=0)
    plain = pixel_intensity(field, q, 0.7, corrected=False)
    assert np.allclose(plain.numpy(), 0.7 * intensity.reshape(2, p_y, q, p_x, q).sum(axis=(2, 4)), rtol=1e-13)


def test_supports_are_per_depth_centred_and_zero_padded(small):
    depths = [8.0, 0.0, -3.0]
    psf = simulate_psf(small, depths, support_threshold=1e-2)
    assert psf.depths_um == tuple(depths) and psf.H.shape[0] == 3
    n_t, n_s = psf.kernel_shape
    assert n_t % 2 == 1 and n_s % 2 == 1
    assert max(s[0] for s in psf.supports) == n_t
    for iz, (rows, cols) in enumerate(psf.supports):
        assert rows % 2 == 1 and cols % 2 == 1
        top, left = (n_t - rows) // 2, (n_s - cols) // 2
        inside = torch.zeros(n_t, n_s, dtype=torch.bool)
        inside[top:top + rows, left:left + cols] = True
        assert torch.all(psf.H[iz][..., ~inside] == 0)
        # The support edge holds values near the threshold; nothing outside exceeded it.
        assert float(psf.H[iz].amax()) > 0
    # A deeper point needs a larger kernel, and a wider depth range a larger array.
    assert psf.supports[0][0] > psf.supports[2][0]
    narrow = simulate_psf(small, [0.0, -3.0], support_threshold=1e-2)
    assert narrow.kernel_shape[0] < n_t


def test_hexagonal_grid_every_class_and_shift_symmetry(small_hex):
    psf = simulate_psf(small_hex, [0.0], kernel_shape=(25, 25), use_symmetry=False)
    n_y, n_x = small_hex.period
    assert psf.H.shape[:3] == (1, n_y, n_x) and n_y != n_x
    c_y, c_x = small_hex.lenslet_centre_px
    # The second lenslet of the rectangle sits half a period away: same pattern.
    other = ((c_y + n_y // 2) % n_y, (c_x + n_x // 2) % n_x)
    scale = float(psf.H.max())
    assert torch.allclose(psf.H[0, c_y, c_x], psf.H[0, other[0], other[1]], rtol=0, atol=1e-10 * scale)
    kernel = psf.H[0, c_y, c_x]
    k = 12
    # In focus on a lenslet axis: concentrated under that (hexagonal) lenslet.
    assert float(kernel[k - 4:k + 5, k - 4:k + 5].sum() / kernel.sum()) > 0.85
    assert torch.all(psf.collected_fraction > 0.9 * psf.collected_fraction_theory)


def test_float32_agrees_with_float64(small):
    a = simulate_psf(small, [-4.0, 4.0], kernel_shape=(31, 31)).H
    b = simulate_psf(small, [-4.0, 4.0], kernel_shape=(31, 31), dtype=torch.float32).H
    assert b.dtype == torch.float32
    assert float((a - b.double()).norm() / a.norm()) < 1e-4


def test_gradients_flow_to_optical_parameters(small):
    depths = [-3.0, 4.0]
    weights = torch.rand(1, 7, 7, 21, 21, generator=torch.Generator().manual_seed(5), dtype=torch.float64)

    def loss(**overrides):
        return (simulate_psf(small, depths, kernel_shape=(21, 21), overrides=overrides).H * weights).sum()

    for name, value, step in (("defocus_offset_um", 0.3, 1e-4), ("na", 0.48, 1e-5), ("pitch_um", 45.6, 1e-4),
                              ("microlens_distance_um", 905.0, 1e-2)):
        x = torch.tensor(value, dtype=torch.float64, requires_grad=True)
        (grad,) = torch.autograd.grad(loss(**{name: x}), x)
        numeric = (loss(**{name: torch.tensor(value + step, dtype=torch.float64)})
                   - loss(**{name: torch.tensor(value - step, dtype=torch.float64)})) / (2 * step)
        assert torch.isfinite(grad) and float(grad) != 0.0
        assert float(grad) == pytest.approx(float(numeric), rel=2e-3), name


def test_clamp_reports_its_energy(small):
    plain = simulate_psf(small, [0.0, 5.0], kernel_shape=(31, 31))
    clamped = simulate_psf(small, [0.0, 5.0], kernel_shape=(31, 31), clamp_relative=1e-2)
    assert torch.all(clamped.clamped_energy > 0)
    assert torch.allclose(clamped.collected_fraction + clamped.clamped_energy, plain.collected_fraction, rtol=1e-12)


# --------------------------------------------------------------------------- coarser voxel grids
def test_coarse_grid_kernels_are_the_native_kernels_at_the_voxel_centres(small):
    # 9-pixel lenslets, 3 voxels per lenslet: voxel m is centred on pixel 3m + 1 exactly, so its
    # kernel must be the one-grid kernel of that pixel's class.
    optics = small.replace(pixel_um=45.5 / 9)
    native = simulate_psf(optics, [0.0, -3.0], kernel_shape=(21, 21))
    coarse = simulate_psf(optics, [0.0, -3.0], kernel_shape=(21, 21), voxels_per_lenslet=3)
    assert coarse.H.shape == (2, 3, 3, 21, 21) and coarse.voxels_per_lenslet == (3, 3)
    assert torch.allclose(coarse.H, native.H[:, 1::3, 1::3], rtol=0, atol=1e-12 * float(native.H.max()))
    assert coarse.computed_classes == 3  # (0, 0), (0, 1), (1, 1); the rest by mirrors and transposition
    assert coarse.voxel_um == pytest.approx((45.5 / 20 / 3,) * 2)  # lenslet pitch in the sample / s


def test_voxel_centred_on_a_pixel_edge_is_imaged_there(small):
    # 8-pixel lenslets, 4 voxels: voxel m is centred at 2m + 0.5 (a pixel edge), anchored at 2m + 1.
    # The mirror about the lenslet axis (3.5) maps voxel 0 onto voxel 3 with their anchors one pixel
    # apart, so K3[j] = flip(K0)[j + 1]; a wrong sub-pixel offset breaks this by a whole pattern.
    optics = small.replace(pixel_um=45.5 / 8)
    direct = simulate_psf(optics, [0.0, -3.0], kernel_shape=(21, 21), voxels_per_lenslet=4, use_symmetry=False)
    H = direct.H
    k0, k3 = H[:, :, 0].flip(-1), H[:, :, 3]
    assert float((k0[..., 1:] - k3[..., :-1]).abs().max()) < 2e-3 * float(H.max())  # window edges only
    assert float((k0 - k3).abs().max()) > 0.1 * float(H.max())
    fast = simulate_psf(optics, [0.0, -3.0], kernel_shape=(21, 21), voxels_per_lenslet=4)
    assert fast.computed_classes < 16  # the edge-centred classes are not mirrored, the others are
    assert torch.allclose(fast.H, H, rtol=0, atol=1e-11 * float(H.max()))


def test_s_equal_to_the_period_is_the_one_grid_psf_bit_for_bit(small):
    a = simulate_psf(small, [0.0, 3.0], kernel_shape=(21, 21))
    b = simulate_psf(small, [0.0, 3.0], kernel_shape=(21, 21), voxels_per_lenslet=7)
    assert torch.equal(a.H, b.H) and b.voxel_grid.native
    with pytest.raises(ValueError, match="outside 1"):
        simulate_psf(small, [0.0], kernel_shape=(21, 21), voxels_per_lenslet=8)


def test_hexagonal_cell_on_a_coarser_grid_mirrors_like_direct_computation(small_hex):
    from lfdeconv.core.voxel_grid import hex_voxels

    assert small_hex.period == (14, 8) and hex_voxels(small_hex.period, 3) == (5, 3)
    fast = simulate_psf(small_hex, [0.0, 3.0], kernel_shape=(25, 25), voxels_per_lenslet=3)
    direct = simulate_psf(small_hex, [0.0, 3.0], kernel_shape=(25, 25), voxels_per_lenslet=3, use_symmetry=False)
    assert fast.H.shape == (2, 5, 3, 25, 25) and fast.computed_classes < 15
    assert torch.allclose(fast.H, direct.H, rtol=0, atol=1e-11 * float(direct.H.max()))
    P = LightFieldProjector(fast.H, lenslet_period=fast.period)
    assert P.volume_shape((28, 16)) == (2, 10, 6)


def test_fft_sizes_are_fast_and_never_smaller():
    from lfdeconv.simulate.sampling import fft_size

    for n in [1, 7, 8, 9, 97, 250, 1341, 1458, 2047]:
        size = fft_size(n)
        assert size >= n and size % 8 == 0 and size < 1.25 * n + 8
        m = size
        for p in (2, 3, 5):
            while m % p == 0:
                m //= p
        assert m == 1


def test_matches_the_output_saved_before_the_speed_work():
    """H of the small preset (5 depths, threshold 1e-2) equals the one saved from the simulator
    before the probe / FFT-size / pruning changes (commit in the file), to the window-truncation
    level: the FFT windows now hold a few more guard samples."""
    ref = np.load(Path(__file__).parents[1] / "data" / "simulate_small_reference.npz")
    psf = simulate_psf("small", [float(z) for z in ref["depths_um"]], support_threshold=1e-2, dtype=torch.float64)
    assert [list(s) for s in psf.supports] == ref["supports"].tolist()
    H = psf.H[:, :4, :4].numpy()
    peak = float(ref["H"].max())
    # Measured: 6.4e-5 of the peak (both are within 5e-5 of a window 40 px wider, see below).
    assert np.abs(H - ref["H"]).max() < 1e-4 * peak
    theory = float(psf.collected_fraction_theory)
    assert np.allclose(psf.truncated_energy.numpy(), ref["truncated_energy"], rtol=0, atol=2e-3 * theory)
    assert np.allclose(psf.cropped_energy[:, :4, :4].numpy(), ref["cropped_energy"][:, :4, :4], rtol=0, atol=5e-3 * theory)


def test_window_truncation_is_below_1e_4_of_the_peak(small, monkeypatch):
    """The propagation window (kernel + guard) cuts the NIP field's slowly decaying tails; a window
    40 px wider changes H by under 1e-4 of its peak (measured 4.7e-5 on the small preset, 4e-7 to
    1.2e-6 on lfm_10x_na03), and the guard is the same for every depth's probe and kernel."""
    from lfdeconv.simulate import psf as psf_module

    depths = [-3.0, 3.0]
    plain = simulate_psf(small, depths, support_threshold=1e-2)
    walk = psf_module.guard_um
    monkeypatch.setattr(psf_module, "guard_um", lambda optics: walk(optics) + 40 * optics.pixel_size_um[0])
    wide = simulate_psf(small, depths, support_threshold=1e-2)
    assert plain.supports == wide.supports
    assert float((plain.H - wide.H).abs().max()) < 1e-4 * float(wide.H.max())
    assert (plain.truncated_energy > wide.truncated_energy).all()


def test_single_precision_is_the_default(small):
    psf = _simulate_psf(small, [0.0], kernel_shape=(21, 21))
    assert psf.H.dtype == torch.float32
    assert _simulate_psf(small, [0.0], kernel_shape=(21, 21), dtype="float64").H.dtype == torch.float64
    with pytest.raises(ValueError, match="float32"):
        _simulate_psf(small, [0.0], kernel_shape=(21, 21), dtype="float16")
