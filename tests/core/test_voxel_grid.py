"""Coarser voxel grids (s voxels per N-pixel lenslet): the convention, the exact transpose, the projector."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import lfdeconv
from lfdeconv import LightFieldProjector, transpose_psf
from lfdeconv.projector import functional as fn
from lfdeconv.transpose.mapping import transpose_index
from lfdeconv.reconstruct import RichardsonLucy
from lfdeconv.core.adjoint import autograd_adjoint, dot_test
from lfdeconv.core.voxel_grid import GridAxis, hex_voxels, voxel_grid

from tests.conftest import random_psf

# (n_z, s_y, s_x, n_t, n_s), lenslet period (N_y, N_x), image (Y, X): N/s whole and not, odd and even
# periods and kernels, s = 1, s = N on one axis only, kernels smaller than a lenslet, images that
# are no whole number of lenslets and images smaller than one lenslet.
CASES = [
    ((2, 3, 3, 11, 9), (7, 7), (23, 19)),  # N/s = 7/3
    ((2, 3, 3, 13, 13), (9, 9), (20, 27)),  # N/s = 3, whole
    ((1, 2, 4, 12, 7), (5, 6), (11, 13)),  # even kernel, N/s = 5/2 and 3/2
    ((2, 4, 3, 10, 16), (8, 6), (17, 24)),  # even periods, N/s = 2 and 2
    ((1, 1, 1, 5, 6), (3, 3), (7, 8)),  # s = 1
    ((2, 5, 2, 9, 9), (5, 4), (12, 10)),  # s = N on rows, N/s = 2 on columns
    ((1, 3, 2, 3, 3), (7, 5), (4, 3)),  # kernel smaller than a lenslet, image smaller than one
    ((1, 4, 3, 25, 21), (15, 11), (33, 30)),  # N/s = 15/4, 11/3
]


def _grid(period, shape):
    return voxel_grid(period, (shape[1], shape[2]))


# -- the convention -----------------------------------------------------------------------------


@pytest.mark.parametrize("N", [1, 2, 5, 8, 15])
def test_native_grid_puts_each_voxel_over_its_pixel(N):
    axis = GridAxis(N, N)
    assert axis.voxel_anchors().tolist() == list(range(N))
    assert axis.pixel_anchors().tolist() == list(range(N))
    assert all(axis.n_voxels(Y) == Y and axis.n_pixels(Y) == Y for Y in range(0, 3 * N + 2))


@pytest.mark.parametrize("N,s", [(7, 3), (8, 3), (15, 5), (15, 4), (6, 4), (5, 1), (2, 2), (9, 8)])
def test_anchors_are_the_pixel_and_voxel_holding_each_centre(N, s):
    axis = GridAxis(N, s)
    o, r = axis.voxel_anchors(), axis.pixel_anchors()
    for m in range(s):  # voxel m's centre (pixel units, pixel q centred at q) lies in anchor pixel o(m)
        centre = (m + 0.5) * N / s - 0.5
        assert o[m] - 0.5 <= centre < o[m] + 0.5
    for u in range(N):  # pixel u's centre lies in the cell of voxel r(u)
        assert r[u] * N / s <= u + 0.5 < (r[u] + 1) * N / s
    assert np.all(np.diff(o) > 0)  # s ≤ N: anchors strictly increase
    for Y in range(0, 4 * N + 1):  # the volume holds the voxels whose anchor pixel is in the image
        inside = sum(1 for v in range(8 * s) if (v // s) * N + o[v % s] < Y)
        assert axis.n_voxels(Y) == inside
        V = axis.n_voxels(Y)
        assert axis.n_voxels(axis.n_pixels(V)) == V and axis.n_pixels(V) <= Y


@pytest.mark.parametrize("bad", [0, 8, 2.5, True])
def test_grid_refuses_voxels_outside_one_to_period(bad):
    with pytest.raises(ValueError, match="voxels per lenslet"):
        voxel_grid((7, 7), bad)


def test_hex_cell_gets_square_voxels():
    assert hex_voxels((14, 8), 3) == (5, 3)  # round(3 · 14 / 8) = 5 rows of 8/3-pixel voxels
    assert hex_voxels((14, 8), 8) == (14, 8)  # s = N_x on the hex cell is one voxel per pixel


# -- the exact transpose ------------------------------------------------------------------------


def _ht_by_definition(H: torch.Tensor, period: tuple[int, int]) -> torch.Tensor:
    """``Ht`` read off the forward model literally: for a pixel ``q`` of each class in a lenslet far
    from the edges and every voxel ``v``, the weight ``H[v mod s, q − P(v) + c]`` with which ``v``
    reaches ``q`` is stored at ``Ht[q mod N, v − R(q) + c']``. Every nonzero weight must land
    inside ``Ht``'s kernel."""
    n_z, s_y, s_x, n_t, n_s = H.shape
    grid = voxel_grid(period, (s_y, s_x))
    (oy, ox), (ry, rx) = [a.voxel_anchors() for a in grid], [a.pixel_anchors() for a in grid]
    out_shape = transpose_index(H.shape, lenslet_period=period).out_shape
    Ht = torch.zeros(tuple(out_shape), dtype=H.dtype)
    ct, cs = out_shape.n_t // 2, out_shape.n_s // 2
    ly, lx = n_t // period[0] + 3, n_s // period[1] + 3  # the lenslet of the pixels, far from the edges
    for uy in range(period[0]):
        qy = ly * period[0] + uy
        for ux in range(period[1]):
            qx = lx * period[1] + ux
            for vy in range(2 * ly * s_y + s_y):
                j = qy - ((vy // s_y) * period[0] + oy[vy % s_y]) + n_t // 2
                if not 0 <= j < n_t:
                    continue
                dy = vy - (ly * s_y + ry[uy])
                for vx in range(2 * lx * s_x + s_x):
                    i = qx - ((vx // s_x) * period[1] + ox[vx % s_x]) + n_s // 2
                    if not 0 <= i < n_s:
                        continue
                    dx = vx - (lx * s_x + rx[ux])
                    assert abs(dy) <= ct and abs(dx) <= cs, "a weight falls outside Ht's kernel"
                    Ht[:, uy, ux, dy + ct, dx + cs] = H[:, vy % s_y, vx % s_x, j, i]
    return Ht


@pytest.mark.parametrize("shape,period,image", CASES)
def test_transpose_equals_the_loop_definition(shape, period, image, gen):
    H = random_psf(shape, gen) + 0.1  # no zeros: a misplaced entry cannot hide
    ref = _ht_by_definition(H, period)
    assert torch.equal(transpose_psf(H, lenslet_period=period), ref)  # compiled path
    assert np.array_equal(transpose_psf(H.numpy(), lenslet_period=period), ref.numpy())
    assert torch.equal(transpose_psf(H.clone().requires_grad_(), lenslet_period=period).detach(), ref)  # torch path
    depths = dict(lfdeconv.transpose_psf_by_depth(H, lenslet_period=period))
    assert torch.equal(torch.stack([depths[z] for z in range(shape[0])]), ref)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16])
def test_transpose_is_a_pure_gather_in_every_dtype(dtype, gen):
    H = random_psf((2, 3, 3, 11, 12), gen).to(dtype)
    Ht = transpose_psf(H, lenslet_period=(7, 8))
    assert Ht.dtype == dtype
    ref = _ht_by_definition(H.double(), (7, 8)).to(dtype)
    assert torch.equal(Ht, ref)
    values = set(H.flatten().tolist()) | {0.0}
    assert set(Ht.flatten().tolist()) <= values  # every value is one of H's, bit for bit


def test_native_grid_is_the_one_grid_transpose_and_tables_stay_small(gen):
    H = random_psf((2, 5, 4, 9, 8), gen)
    assert torch.equal(transpose_psf(H, lenslet_period=(5, 4)), transpose_psf(H))
    index = transpose_index((11, 3, 3, 181, 181), lenslet_period=(15, 15))
    assert index.class_y.shape == (15, index.out_shape.n_t) and index.class_x.shape == (15, index.out_shape.n_s)
    assert index.out_shape.n_t < 181 // 3  # kernels are measured in voxels: about (181 · 3 / 15) + 3


def test_prevedel_mode_refuses_a_coarser_grid(gen):
    with pytest.raises(ValueError, match="exact"):
        transpose_psf(random_psf((1, 3, 3, 9, 9), gen), transpose_mode="prevedel", lenslet_period=(7, 7))


def test_voxels_more_than_pixels_are_refused(gen):
    with pytest.raises(ValueError, match="outside 1"):
        transpose_psf(random_psf((1, 5, 5, 9, 9), gen), lenslet_period=(3, 3))


# -- the projector ------------------------------------------------------------------------------


@pytest.mark.parametrize("shape,period,image", CASES)
def test_projector_matches_the_definitions(shape, period, image, gen):
    H = random_psf(shape, gen)
    P = LightFieldProjector(H, lenslet_period=period)
    V = P.volume_shape(image)
    g = torch.rand(V, generator=gen, dtype=torch.float64)
    f = torch.rand(image, generator=gen, dtype=torch.float64)
    grid = _grid(period, shape)
    out = P(g, image_shape=image)
    ref = fn.forward_project_direct(g, H, grid=grid, image_shape=image)
    assert out.shape == image
    assert torch.allclose(out, ref, rtol=0, atol=1e-13 * float(ref.abs().max()))
    back = P.back_project(f)
    assert back.shape == V
    ref_b = fn.back_project_direct(f, transpose_psf(H, lenslet_period=period), grid=grid, volume_shape=V[1:])
    assert torch.allclose(back, ref_b, rtol=0, atol=1e-13 * float(ref_b.abs().max()))


@pytest.mark.parametrize("shape,period,image", CASES)
def test_backprojection_is_autograds_vjp_elementwise(shape, period, image, gen):
    H = random_psf(shape, gen)
    P = LightFieldProjector(H, lenslet_period=period)
    V = P.volume_shape(image)
    f = torch.randn(image, generator=gen, dtype=torch.float64)
    # autograd of the definition itself, not of the polyphase kernels
    direct = lambda v: fn.forward_project_direct(v, H, grid=_grid(period, shape), image_shape=image)
    ref = autograd_adjoint(direct, torch.zeros(V, dtype=torch.float64), f)
    back = P.back_project(f)
    assert torch.allclose(back, ref, rtol=0, atol=1e-12 * float(ref.abs().max()))
    # and the projector's own autograd pair: its gradient is the back projection
    g = torch.rand(V, generator=gen, dtype=torch.float64, requires_grad=True)
    (grad,) = torch.autograd.grad(P.forward_project(g, image_shape=image), g, f)
    assert torch.equal(grad, back)


@pytest.mark.parametrize("dtype,bar", [(torch.float64, 1e-14), (torch.float32, 1e-6)])
@pytest.mark.parametrize("shape,period,image", CASES)
def test_dot_test(shape, period, image, dtype, bar):
    for seed in range(3):
        gen = torch.Generator().manual_seed(seed)
        H = random_psf(shape, gen, dtype)
        P = LightFieldProjector(H, lenslet_period=period)
        V = P.volume_shape(image)
        for g, f in (
            (torch.randn(V, generator=gen, dtype=dtype), torch.randn(image, generator=gen, dtype=dtype)),
            (torch.rand(V, generator=gen, dtype=dtype), torch.rand(image, generator=gen, dtype=dtype)),
        ):
            err = dot_test(lambda v: P.forward_project(v, image_shape=image), P.back_project, g, f)
            assert err < bar, (seed, err)


def test_dot_test_catches_the_one_grid_transpose_on_a_coarser_grid(gen):
    # The one-grid mapping applied to a coarse H (classes s, pixels N) is the wrong adjoint.
    H = random_psf((1, 3, 3, 11, 11), gen)
    P = LightFieldProjector(H, lenslet_period=(7, 7))
    wrong = fn.polyphase_weight(transpose_psf(H), depth_in_input=False)
    back = lambda f: fn.back_project(f[None], wrong, (3, 3), (11, 11))[0]
    g = torch.rand(P.volume_shape((15, 15)), generator=gen, dtype=torch.float64)
    f = torch.rand(15, 15, generator=gen, dtype=torch.float64)
    assert dot_test(lambda v: P.forward_project(v, image_shape=(15, 15)), lambda f: back(f)[:, :6, :6], g, f) > 1e-3


def test_native_grid_projector_is_bit_for_bit_the_one_grid_projector(gen):
    H = random_psf((2, 5, 4, 9, 8), gen, torch.float32)
    g = torch.rand(2, 13, 11, generator=gen)
    f = torch.rand(13, 11, generator=gen)
    P0, P1 = LightFieldProjector(H), LightFieldProjector(H, lenslet_period=(5, 4))
    assert torch.equal(P0.weight_forward, P1.weight_forward) and torch.equal(P0.weight_back, P1.weight_back)
    assert torch.equal(P0(g), P1(g)) and torch.equal(P0.back_project(f), P1.back_project(f))
    assert P1.volume_shape((13, 11)) == (2, 13, 11)


def test_channels_per_tap_are_voxel_classes_in_and_pixel_classes_out(gen):
    P = LightFieldProjector(random_psf((3, 2, 3, 13, 13), gen), lenslet_period=(7, 8))
    assert P.weight_forward.shape[2:] == (7 * 8, 3 * 2 * 3)
    assert P.weight_back.shape[2:] == (3 * 2 * 3, 7 * 8)
    assert P.period == (7, 8) and P.voxels_per_lenslet == (2, 3)


def test_image_shape_follows_a_background_or_the_last_back_projection(gen):
    H = random_psf((1, 3, 3, 11, 11), gen)
    P = LightFieldProjector(H, lenslet_period=(7, 7))
    g = torch.rand(P.volume_shape((19, 19)), generator=gen, dtype=torch.float64)  # 8 voxels: o = (1, 3, 5)
    assert P(g).shape == (18, 18)  # the smallest image with 8 voxels: P(7) + 1 = 2·7 + o(1) + 1
    P.back_project(torch.ones(19, 19, dtype=torch.float64))
    assert P(g).shape == (19, 19)
    Pb = LightFieldProjector(H, background=torch.ones(19, 19, dtype=torch.float64), lenslet_period=(7, 7))
    assert Pb(g).shape == (19, 19)
    with pytest.raises(ValueError, match="volume_shape"):
        P(g, image_shape=(21, 21))  # 21 pixels hold 9 voxels, not 8


def test_richardson_lucy_on_a_coarser_grid_lowers_the_nll(gen):
    H = random_psf((2, 3, 3, 15, 15), gen, torch.float32)
    P = LightFieldProjector(H, background=1.0, lenslet_period=(7, 7))
    truth = torch.rand(P.volume_shape((30, 30)), generator=gen)
    image = torch.poisson(P(truth, image_shape=(30, 30)), generator=gen)
    rl = RichardsonLucy(P, max_iter=15)
    est = rl(image)
    assert est.shape == truth.shape
    assert all(b <= a + 1e-6 * abs(a) for a, b in zip(rl.history.nll, rl.history.nll[1:]))
    assert rl.history.nll[-1] < rl.history.nll[0]


# -- runs ---------------------------------------------------------------------------------------


def test_a_run_with_voxels_per_lenslet_records_the_voxel_size(tmp_path):
    from lfdeconv.config import config_from_mapping
    import tifffile
    from lfdeconv.pipeline import execute

    mapping = {
        "seed": 0, "dtype": "float32",
        "psf": {"simulate": {"optics": "small", "options": {"kernel_shape": [21, 21]}}},
        "scene": {"depths_um": [-3.0, 3.0], "background": 1.0, "voxels_per_lenslet": 3},
        "reconstruction": {"method": "rl", "iterations": 3},
        "data": {"synthetic": {"phantom": "beads", "size": [30, 30], "count": 3, "photons": 100.0}},
        "output": {"dir": str(tmp_path / "run"), "figure": None},
    }
    metrics = execute(config_from_mapping(mapping), quiet=True)
    pixel_um = 6.5 / 20.0  # small preset: 6.5 µm pixels, 20x
    assert metrics["voxel_um"][1:] == pytest.approx([pixel_um * 7 / 3] * 2)  # 7-pixel lenslets, 3 voxels each
    volume = tifffile.imread(tmp_path / "run" / "volume.tif")
    assert volume.shape == (2, 13, 13)  # 30 px = 4 lenslets + 2 px; o = (1, 3, 5): 4·3 + 1 voxels
    with pytest.raises(lfdeconv.config.schema.ConfigError, match="voxels_per_lenslet"):
        config_from_mapping({**mapping, "scene": {**mapping["scene"], "voxels_per_lenslet": 0}})
    bad = {**mapping, "scene": {**mapping["scene"], "voxels_per_lenslet": 8}, "output": {"dir": str(tmp_path / "bad")}}
    with pytest.raises(lfdeconv.config.schema.ConfigError, match="voxels_per_lenslet"):
        execute(config_from_mapping(bad), quiet=True)


def test_expanding_a_coarse_volume_keeps_each_cells_light():
    from lfdeconv.core.voxel_grid import expand_to_pixels

    grid = voxel_grid((6, 6), 3)  # cells of 2 × 2 pixels
    v = torch.arange(2 * 6 * 6, dtype=torch.float64).reshape(2, 6, 6)
    out = expand_to_pixels(v, grid, (12, 12))
    assert out.shape == (2, 12, 12)
    assert torch.equal(out[:, ::2, ::2], v / 4) and torch.equal(out[:, 1::2, 1::2], v / 4)
    assert torch.allclose(out.sum(), v.sum())
    assert np.array_equal(expand_to_pixels(v.numpy(), grid, (12, 12)), out.numpy())
    native = voxel_grid((5, 5))
    assert torch.equal(expand_to_pixels(v[:, :5, :5], native, (5, 5)), v[:, :5, :5])


@pytest.mark.parametrize("shape,period", [((2, 3, 3, 11, 9), (7, 7)), ((1, 2, 4, 12, 7), (5, 6)), ((2, 5, 4, 9, 8), (5, 4))])
def test_white_model_is_the_image_of_a_uniform_volume_on_a_coarser_grid(shape, period, gen):
    from lfdeconv.raw.sensor import periodic_white_model

    H = random_psf(shape, gen)
    P = LightFieldProjector(H, lenslet_period=period)
    k = 6  # lenslets per side; the centre lenslet sees no edge
    image_shape = (k * period[0], k * period[1])
    white = P(torch.ones(P.volume_shape(image_shape), dtype=torch.float64), image_shape=image_shape)
    model = periodic_white_model(H, period)
    assert model.shape == period
    centre = white[3 * period[0] : 4 * period[0], 3 * period[1] : 4 * period[1]]
    assert np.allclose(model, centre.numpy(), rtol=1e-12)


def test_gradient_reconstruction_on_a_coarser_grid(gen):
    from lfdeconv import GradientReconstruction

    P = LightFieldProjector(random_psf((2, 3, 3, 15, 15), gen, torch.float32), background=1.0, lenslet_period=(7, 7))
    image = torch.poisson(P(torch.rand(P.volume_shape((30, 30)), generator=gen), image_shape=(30, 30)), generator=gen)
    model = GradientReconstruction(P, image)
    history = model.fit(5, "adam", lr=0.1)
    assert model.volume().shape == (2, 13, 13)
    assert history.final_loss < history.loss[0]


def test_a_saved_coarse_psf_is_read_back_on_its_grid(tmp_path):
    import tifffile

    from lfdeconv.cli.app import main as cli_main
    from lfdeconv.config import config_from_mapping
    from lfdeconv.pipeline import execute

    first = {
        "seed": 0, "dtype": "float32",
        "psf": {"simulate": {"optics": "small", "options": {"kernel_shape": [21, 21]}}, "save": "psf.npz"},
        "scene": {"depths_um": [-3.0, 3.0], "background": 1.0, "voxels_per_lenslet": 3},
        "reconstruction": {"method": "rl", "iterations": 2},
        "data": {"synthetic": {"phantom": "beads", "size": [30, 30], "count": 3, "photons": 100.0}},
        "output": {"dir": str(tmp_path / "a"), "figure": None},
    }
    execute(config_from_mapping(first), quiet=True)
    second = {
        "dtype": "float32", "psf": {"file": str(tmp_path / "a" / "psf.npz")},
        "scene": {"depths_um": [-3.0, 3.0], "background": 1.0},
        "reconstruction": {"method": "rl", "iterations": 2},
        "data": {"images": [str(tmp_path / "a" / "image.tif")]},
        "output": {"dir": str(tmp_path / "b"), "figure": None},
    }
    execute(config_from_mapping(second), quiet=True)
    assert tifffile.imread(tmp_path / "b" / "volume.tif").shape == (2, 13, 13)  # the 3-voxel grid, not one per pixel
    # the one-grid transpose command refuses it rather than transposing it wrongly
    assert cli_main(["transpose", str(tmp_path / "a" / "psf.npz"), "-o", str(tmp_path / "ht.npz")]) != 0
    assert not (tmp_path / "ht.npz").exists()
