"""Modelling only what the scene needs: depths, region, background, cropped kernels."""
from __future__ import annotations

import pytest
import torch

import lfdeconv
from lfdeconv import LightFieldProjector
from lfdeconv.projector.scene import Scene, crop_kernels, kernel_support, restrict_psf

from tests.conftest import random_psf


def test_region_of_interest_is_exact_for_a_volume_inside_it(gen):
    """Arbitrary (unaligned) origin: the rolled lattice reproduces the full model exactly."""
    H = random_psf((2, 3, 4, 7, 9), gen)
    full = LightFieldProjector(H)
    roi = (5, 19, 7, 22)  # y0, y1, x0, x1: not multiples of the period
    vol = torch.zeros((2, 24, 30), dtype=torch.float64)
    vol[:, roi[0] : roi[1], roi[2] : roi[3]] = torch.rand((2, 14, 15), generator=gen, dtype=torch.float64)
    scene = Scene(roi=roi)
    P, _ = scene.build_projector(H)
    inside = P(scene.crop_image(vol))
    assert torch.allclose(inside, full(vol)[roi[0] : roi[1], roi[2] : roi[3]], rtol=1e-13, atol=1e-13)
    back = scene.embed_volume(P.back_project(inside), 2, (24, 30))
    assert back.shape == (2, 24, 30) and bool((back[:, :5] == 0).all())


def test_depth_subset_equals_full_model_with_empty_depths(gen):
    H = random_psf((5, 3, 3, 7, 7), gen)
    vol = torch.zeros((5, 12, 12), dtype=torch.float64)
    vol[[1, 3]] = torch.rand((2, 12, 12), generator=gen, dtype=torch.float64)
    scene = Scene(depths=[1, 3])
    P, _ = scene.build_projector(H)
    assert P.n_z == 2
    assert torch.allclose(P(vol[[1, 3]]), LightFieldProjector(H)(vol), rtol=1e-13, atol=1e-14)
    # the projector's memory follows the modelled depths
    assert P.weight_forward.numel() * 5 == LightFieldProjector(H).weight_forward.numel() * 2


def test_kernel_crop_without_loss_is_exact(gen):
    H = torch.zeros((2, 3, 3, 15, 15), dtype=torch.float64)
    H[:, :, :, 4:11, 5:10] = random_psf((2, 3, 3, 7, 5), gen)  # support: rows 4..10, cols 5..9 around centre 7
    cropped, report = crop_kernels(H, 0.0)
    assert cropped.shape == (2, 3, 3, 7, 5)
    assert report.kernel_before == (15, 15) and report.kernel_after == (7, 5)
    assert report.max_dropped_energy == 0.0
    vol = torch.rand((2, 10, 11), generator=gen, dtype=torch.float64)
    assert torch.allclose(LightFieldProjector(cropped)(vol), LightFieldProjector(H)(vol), rtol=1e-13, atol=1e-14)


def test_kernel_crop_reports_the_energy_it_drops(gen):
    # a kernel that decays from the centre: a threshold crops its tails
    n = 21
    r2 = (torch.arange(n) - n // 2).double() ** 2
    blob = torch.exp(-(r2[:, None] + r2[None, :]) / (2 * 3.0**2))
    H = blob.expand(2, 3, 3, n, n).clone() * torch.tensor([1.0, 2.0], dtype=torch.float64).view(2, 1, 1, 1, 1)
    H[1] = torch.exp(-(r2[:, None] + r2[None, :]) / (2 * 1.5**2))  # depth 1 is narrower
    half = kernel_support(H, 0.01)
    assert half[0][0] > half[1][0]  # the wider depth has the larger support
    cropped, report = crop_kernels(H, 0.01)
    assert report.kernel_after == (2 * half[0][0] + 1, 2 * half[0][1] + 1)
    # flux of a constant volume over whole lattice cells, far from the borders, loses exactly the reported fraction
    vol = torch.zeros((2, 60, 60), dtype=torch.float64)
    vol[:, 24:36, 24:36] = 1.0
    full, crop = LightFieldProjector(H)(vol).sum(), LightFieldProjector(cropped)(vol).sum()
    assert 0 < report.dropped_energy[0] < 0.01
    assert float(1 - crop / full) == pytest.approx(
        sum(report.dropped_energy[z] * float(H[z].sum()) for z in range(2)) / float(H.sum()), rel=1e-9
    )


def test_scene_errors(gen):
    H = random_psf((3, 3, 3, 5, 5), gen)
    with pytest.raises(ValueError, match=r"scene.depths \[5\] out of range for a PSF with n_z=3"):
        restrict_psf(H, Scene(depths=[0, 5]))
    with pytest.raises(ValueError, match="lists a depth twice"):
        restrict_psf(H, Scene(depths=[1, 1]))
    with pytest.raises(ValueError, match="scene.depths is empty"):
        restrict_psf(H, Scene(depths=[]))
    with pytest.raises(ValueError, match="kernel threshold must be in"):
        restrict_psf(H, Scene(kernel_threshold=1.5))
    with pytest.raises(ValueError, match="does not lie inside the image"):
        Scene(roi=(0, 50, 0, 5)).crop_image(torch.zeros((10, 10)))


def test_phantom_objects_stay_on_the_scene_depths():
    """make_phantom(depths=...) leaves the other planes empty for every kind, shells included."""
    import numpy as np

    from lfdeconv.simulate.phantom import PHANTOM_KINDS, make_phantom

    for kind in PHANTOM_KINDS:
        vol = make_phantom(kind, (5, 24, 24), 6, np.random.default_rng(3), depths=[1, -2])
        assert vol.max() == 1.0
        assert np.all(vol[[0, 2, 4]] == 0), kind
        assert vol[1].max() > 0 or vol[3].max() > 0
    with pytest.raises(ValueError, match="plane indices"):
        make_phantom("beads", (5, 24, 24), 2, np.random.default_rng(3), depths=[5])


def test_volume_metrics_on_planes_too_small_for_an_ssim_window():
    import numpy as np

    from lfdeconv.reconstruct.metrics import volume_metrics

    rng = np.random.default_rng(0)
    truth = rng.random((2, 2, 9))
    m = volume_metrics(truth, truth + 0.01)
    assert np.isnan(m["ssim"]) and np.isfinite(m["psnr_db"]) and m["nrmse"] > 0
    big = rng.random((2, 8, 9))
    assert 0 < volume_metrics(big, big + 0.01 * rng.random((2, 8, 9)))["ssim"] <= 1


def test_crop_report_gives_the_kernel_size_as_given(gen):
    """An even kernel is padded to odd before cropping; the report still names the size the user gave."""
    H = random_psf((1, 3, 3, 10, 8), gen)
    cropped, report = crop_kernels(H, 0.0)
    assert report.kernel_before == (10, 8)
    assert report.kernel_after == tuple(cropped.shape[-2:]) == (11, 9)  # nothing cropped, padding kept


def test_scene_projector_uses_the_transpose_mode(gen):
    """The mode reaches the projector: its back projection is the prevedel Ht, not the exact one."""
    H = random_psf((2, 3, 3, 9, 9), gen)
    f = torch.rand((12, 12), generator=gen, dtype=torch.float64)
    exact, _ = Scene().build_projector(H)
    with pytest.warns(lfdeconv.CompatibilityWarning):
        compat, _ = Scene(roi=(0, 12, 0, 12)).build_projector(H, transpose_mode="prevedel")
    assert exact.transpose_mode == "exact" and compat.transpose_mode == "prevedel"
    assert not torch.allclose(compat.back_project(f), exact.back_project(f))
    with pytest.warns(lfdeconv.CompatibilityWarning):
        reference = LightFieldProjector(H, transpose_mode="prevedel")
    assert torch.equal(compat.back_project(f), reference.back_project(f))


@pytest.mark.parametrize("which", ["background", "gain"])
def test_per_pixel_images_are_cropped_with_the_region(which, gen):
    """A whole-image background or gain is cut to the region, as the image is; a region-sized one is kept."""
    H = random_psf((2, 3, 4, 7, 9), gen)
    roi = (5, 19, 7, 22)
    full_image = 0.5 + torch.rand((24, 30), generator=gen, dtype=torch.float64)
    vol = torch.zeros((2, 24, 30), dtype=torch.float64)
    vol[:, roi[0] : roi[1], roi[2] : roi[3]] = torch.rand((2, 14, 15), generator=gen, dtype=torch.float64)
    full = LightFieldProjector(H, **{which: full_image})
    scene = Scene(roi=roi, **{which: full_image})
    P, _ = scene.build_projector(H)
    expected = full(vol)[roi[0] : roi[1], roi[2] : roi[3]]
    assert torch.allclose(P(scene.crop_image(vol)), expected, rtol=1e-13, atol=1e-13)
    region_sized = full_image[roi[0] : roi[1], roi[2] : roi[3]]
    P2, _ = Scene(roi=roi, **{which: region_sized}).build_projector(H)
    assert torch.equal(getattr(P2, which), region_sized)
    with pytest.raises(ValueError, match=f"scene.{which} has shape \\(10, 10\\)"):
        Scene(roi=roi, **{which: full_image[:10, :10]}).build_projector(H)


def test_a_broadcastable_gain_keeps_its_size_one_axis(gen):
    H = random_psf((1, 3, 3, 5, 5), gen)
    column_gain = 0.5 + torch.rand((1, 30), generator=gen, dtype=torch.float64)
    P, _ = Scene(roi=(2, 12, 4, 20), gain=column_gain).build_projector(H)
    assert torch.equal(P.gain, column_gain[:, 4:20])


def test_build_projector_returns_a_named_pair_and_projector_is_a_deprecated_alias(gen):
    H = random_psf((2, 3, 3, 9, 9), gen)
    scene = Scene(kernel_threshold=1e-3)
    built = scene.build_projector(H)
    assert built.projector is built[0] and built.crop is built[1] and built.crop is not None
    with pytest.warns(DeprecationWarning, match="build_projector"):
        old, crop = scene.projector(H)
    g = torch.rand((2, 9, 9), generator=gen, dtype=torch.float64)
    assert torch.equal(old(g), built.projector(g)) and crop == built.crop
