"""The depth-dependent anti-aliasing filter (Stefanoiu et al. 2019) and Richardson–Lucy with it."""
from __future__ import annotations

import math

import pytest
import torch

from lfdeconv import LightFieldProjector
from lfdeconv.reconstruct.antialias import DepthLowPass, lanczos_kernel, sampling_period_um, widths_for_optics
from lfdeconv.reconstruct import RichardsonLucy
from lfdeconv.reconstruct.losses import poisson_nll
from lfdeconv.simulate import load_optics, simulate_psf


def test_constant_volume_is_unchanged_edges_included():
    flt = DepthLowPass([0.5, 1.0, 2.3, (7.0, 3.5), 11.0])
    for c in (1.0, 3.7e-3, 2.5e4):
        v = torch.full((2, 5, 17, 23), c, dtype=torch.float64)
        assert torch.allclose(flt(v), v, rtol=1e-13, atol=0)
    assert not DepthLowPass([2.0]).is_identity and DepthLowPass([1.0, 0.3]).is_identity


def test_lanczos_kernel_passes_below_and_stops_above_its_cutoff():
    width = 4.0  # cutoff 1/(2·4) = 0.125 cycles per voxel
    h = lanczos_kernel(width)
    assert h.numel() % 2 == 1 and torch.allclose(h, h.flip(0)) and float(h.sum()) == pytest.approx(1.0, abs=1e-15)
    x = torch.arange(400, dtype=torch.float64)
    flt = DepthLowPass([width])

    def gain(freq: float) -> float:
        wave = torch.cos(2 * math.pi * freq * x)[None, None, None, :].expand(1, 1, 9, 400) + 2.0
        out = flt(wave)[0, 0, 4, 100:300] - 2.0
        return float(out.abs().max())

    assert gain(0.02) > 0.9  # a sixth of the cutoff passes
    assert gain(0.25) < 0.05  # twice the cutoff (the lenslet-periodic pattern) is stopped
    assert lanczos_kernel(0.9).tolist() == [1.0]


def test_sampling_period_is_the_lenslet_pitch_near_focus_and_shrinks_as_one_over_z():
    p, na, n = 2.275, 0.5, 1.33
    tan_theta = math.tan(math.asin(na / n))
    w = sampling_period_um([0.0, 0.5, -0.5, 10.0, -20.0], p, na, n)
    assert w[0] == w[1] == w[2] == p  # the cone covers at most one lenslet
    assert w[3] == pytest.approx(p * p / (2 * 10.0 * tan_theta)) and w[4] == pytest.approx(w[3] / 2)
    knee = p / (2 * tan_theta)  # where the cone spans one lenslet: continuous there
    assert sampling_period_um([knee * 0.999, knee * 1.001], p, na, n) == pytest.approx([p, p], rel=2e-3)
    with pytest.raises(ValueError, match="NA"):
        sampling_period_um([0.0], p, 1.4, 1.33)


def test_filter_is_differentiable():
    flt = DepthLowPass([2.5, 1.5])
    v = (torch.rand(2, 5, 4, dtype=torch.float64) + 0.5).requires_grad_()
    assert torch.autograd.gradcheck(flt, (v,), fast_mode=True)


@pytest.fixture(scope="module")
def native_plane_scene():
    """A small simulated LFM with a thin ring exactly at the native focal plane and beads off it."""
    optics = load_optics("small")
    depths = [-4.0, 0.0, 4.0]
    psf = simulate_psf(optics, depths, support_threshold=1e-2, dtype=torch.float32)
    P = LightFieldProjector(psf.H, background=2.0)
    yy, xx = torch.meshgrid(torch.arange(63.0), torch.arange(63.0), indexing="ij")
    truth = torch.zeros(3, 63, 63)
    r = torch.sqrt((yy - 31.3) ** 2 + (xx - 30.7) ** 2)
    truth[1] = torch.exp(-((r - 13) ** 2) / (2 * 1.5**2))
    truth[0] = torch.exp(-((yy - 20) ** 2 + (xx - 40) ** 2) / 8.0)
    truth[2] = torch.exp(-((yy - 44) ** 2 + (xx - 22) ** 2) / 8.0)
    truth *= 50
    image = torch.poisson(P(truth), generator=torch.Generator().manual_seed(1))
    return optics, depths, P, truth, image


def _corr(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / (a.norm() * b.norm()))


def test_filter_improves_the_native_plane_and_reports_its_nll(native_plane_scene):
    optics, depths, P, truth, image = native_plane_scene
    widths = widths_for_optics(optics, depths, optics.voxel_pitch_um)
    assert widths[1] == pytest.approx((7.0, 7.0))  # the lenslet pitch at the native plane, 7 voxels
    plain = RichardsonLucy(P, max_iter=30)
    filtered = RichardsonLucy(P, max_iter=30, antialias=True, antialias_widths=widths)
    g0, g1 = plain(image), filtered(image)
    c0, c1 = _corr(g0[1], truth[1]), _corr(g1[1], truth[1])
    print(f"native-plane correlation with the truth: {c0:.3f} plain, {c1:.3f} filtered")
    assert c1 > c0 + 0.07, (c0, c1)  # measured: 0.47 plain, 0.61 filtered (half of that gain required)
    hist = filtered.history
    assert hist.antialias_widths == [tuple(w) for w in widths] and plain.history.antialias_widths is None
    assert len(hist.nll) == 30 and math.isfinite(hist.final_nll)
    # the reported NLL is that of the filtered estimate the run returns
    assert hist.final_nll == pytest.approx(float(poisson_nll(P(g1).double(), image.double())), rel=1e-5)


def test_antialias_errors(native_plane_scene):
    _, _, P, _, _ = native_plane_scene
    with pytest.raises(ValueError, match="antialias_widths"):
        RichardsonLucy(P, antialias=True)
    with pytest.raises(ValueError, match="depths"):
        RichardsonLucy(P, antialias=DepthLowPass([2.0, 2.0]))
    with pytest.raises(ValueError, match="antialias=True"):
        RichardsonLucy(P, antialias_widths=[1.0, 2.0, 3.0])


def test_a_run_finds_the_optics_of_its_widths_or_refuses_before_the_psf(tmp_path):
    import numpy as np

    from lfdeconv.config import ConfigError, config_from_mapping, to_mapping
    from lfdeconv.io import write_psf
    from lfdeconv.pipeline.solve import antialias_optics, antialias_widths
    from lfdeconv.raw.sensor import rectified_optics

    def cfg(psf, reconstruction, data=None):
        return config_from_mapping({"psf": psf, "scene": {"depths_um": [-4.0, 0.0, 4.0]},
                                    "reconstruction": reconstruction, "data": data or {"synthetic": {}}})

    assert antialias_optics(cfg({"simulate": {"optics": "small"}}, {})) is None  # off
    assert antialias_optics(cfg({"simulate": {"optics": "small"}},
                                {"antialias": True, "options": {"antialias_widths": [1, 2, 1]}})) is None  # by hand
    small = load_optics("small")
    assert antialias_optics(cfg({"simulate": {"optics": "small"}}, {"antialias": True})) == small
    assert antialias_optics(cfg({"simulate": {"optics": "small"}}, {"options": {"antialias": True}})) == small
    raw = {"raw": {"image": "f.tif", "white": "w.tif", "pixels_per_lenslet": 5}}
    assert antialias_optics(cfg({"simulate": {"optics": "small"}}, {"antialias": True}, raw)) == \
        rectified_optics("small", 5)
    H = np.ones((3, 1, 1, 3, 3), np.float32)
    write_psf(tmp_path / "bare.npz", H, "H", depths_um=[-4.0, 0.0, 4.0])
    write_psf(tmp_path / "saved.npz", H, "H", depths_um=[-4.0, 0.0, 4.0], metadata={"optics": to_mapping(small)})
    assert antialias_optics(cfg({"file": str(tmp_path / "saved.npz")}, {"antialias": True})) == small
    with pytest.raises(ConfigError, match=r"records none; give the widths \(reconstruction.options.antialias_widths"):
        antialias_optics(cfg({"file": str(tmp_path / "bare.npz")}, {"antialias": True}))
    w = antialias_widths(small, [-4.0, 0.0, 4.0], small.voxel_pitch_um)
    assert w == [tuple(p) for p in widths_for_optics(small, [-4.0, 0.0, 4.0], small.voxel_pitch_um)]
    with pytest.raises(ConfigError, match="reconstruction.antialias"):
        cfg({"simulate": {"optics": "small"}}, {"antialias": True, "method": "gradient"})


def test_pixel_ray_slopes_follow_the_sine_condition_and_the_aperture():
    from lfdeconv.reconstruct.antialias import pixel_ray_slopes

    optics = load_optics("small")            # 7 px per lenslet, f-number matched: the outer pixels reach the NA
    t = pixel_ray_slopes(optics)
    N = optics.period[1]
    assert len(t) == N and t == pytest.approx([-v for v in reversed(t)])
    sin_outer = optics.magnification * math.sin(math.atan(3 * optics.pitch_um / N / optics.f_microlens_um)) / optics.immersion_index
    assert t[-1] == pytest.approx(math.tan(math.asin(sin_outer)))
    assert sin_outer < optics.na / optics.immersion_index
    narrow = optics.replace(na=0.25)         # half the aperture: the outer pixels see no light
    assert len(pixel_ray_slopes(narrow)) < N


def test_sample_gap_is_the_pitch_at_focus_and_follows_the_sample_positions():
    from lfdeconv.reconstruct.antialias import sample_gap_um

    p, t = 2.0, [-0.75, -0.25, 0.25, 0.75]   # four pixels' slopes
    fp = sample_gap_um([0.0, 0.5, -1.0, 4.0], p, t)
    assert fp[0] == p                          # every pixel samples the lenslet's axis
    assert fp[1] == pytest.approx(p - 0.5 * 1.5) and fp[2] == pytest.approx(p - 1.5)
    assert fp[3] == pytest.approx(p / 4)       # the clusters touch: the pixel pitch
    gap = sample_gap_um([0.0, 0.5, 2.0], p, t, reach="gap")
    assert gap[0] == p
    assert gap[1] == pytest.approx(p - 0.75)   # samples at ±0.125, ±0.375 µm: the wrap-around gap
    # at z = 2 µm the samples sit at ±0.5, ±1.5 µm: modulo 2 µm at 0.5 and 1.5 only, a gap of 1 µm
    assert gap[2] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="reach"):
        sample_gap_um([0.0], p, t, reach="x")
    with pytest.raises(ValueError, match="aperture"):
        sample_gap_um([0.0], p, [])


def test_widths_for_optics_by_model():
    optics = load_optics("small")
    depths = [-6.0, 0.0, 0.2, 6.0]
    voxel = optics.voxel_pitch_um
    N = optics.period[1]
    for model in ("blur", "footprint", "gap"):
        w = widths_for_optics(optics, depths, voxel, model=model)
        assert w[1] == pytest.approx((N, N))   # the native plane: the lenslet pitch
    foot = widths_for_optics(optics, depths, voxel, model="footprint")
    blur = widths_for_optics(optics, depths, voxel, model="blur")
    assert foot[2][1] < blur[2][1] and foot[0][1] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="model"):
        widths_for_optics(optics, depths, voxel, model="box")


def test_filtering_the_update_keeps_rl_fixed_points_and_filtering_the_estimate_does_not():
    """At a fixed point of RL (data = H g exactly, started at g) the correction is 1 everywhere: the filtered
    update leaves g as it is, the filtered estimate blurs it."""
    gen = torch.Generator().manual_seed(5)
    P = LightFieldProjector(torch.rand((2, 4, 4, 9, 9), generator=gen, dtype=torch.float64) + 0.1)
    g = torch.zeros((2, 24, 24), dtype=torch.float64)
    g[0, 8, 9] = 5.0
    g[1, 15, 4] = 3.0
    g += 0.01
    image = P.forward_project(g)
    widths = [4.0, 4.0]
    upd = RichardsonLucy(P, max_iter=3, antialias=True, antialias_widths=widths, antialias_target="update")(image, init=g)
    est = RichardsonLucy(P, max_iter=3, antialias=True, antialias_widths=widths, antialias_target="estimate")(image, init=g)
    assert torch.allclose(upd, g, rtol=1e-9, atol=1e-12)
    assert float((est - g).abs().max()) > 0.5
    with pytest.raises(ValueError, match="antialias_target"):
        RichardsonLucy(P, antialias=True, antialias_widths=widths, antialias_target="volume")
