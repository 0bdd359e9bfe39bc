"""The deepinv adapter: deepinv's own adjointness check and its MLEM solver on a light field."""
from __future__ import annotations

import pytest
import torch

from lfdeconv import LightFieldProjector, RichardsonLucy

from tests.conftest import random_psf

try:  # deepinv may be missing, or installed and failing on import (a torchvision built for another torch)
    import deepinv as dinv

    from lfdeconv.interop.deepinv import LightFieldPhysics
except Exception as exc:  # noqa: BLE001 - any failure to import skips the module, with its reason
    pytest.skip(f"deepinv cannot be imported: {type(exc).__name__}: {' '.join(str(exc).split())}",
                allow_module_level=True)


def _projector(gen, background=None, gain=True):
    H = random_psf((3, 3, 4, 7, 9), gen)
    g = 0.5 + torch.rand((11, 13), generator=gen, dtype=torch.float64) if gain else None
    return LightFieldProjector(H, background=background, gain=g)


def test_deepinv_adjointness_test_passes_and_catches_a_wrong_adjoint(gen):
    P = _projector(gen)
    physics = LightFieldPhysics(P)
    u = torch.rand((1, 3, 11, 13), generator=gen, dtype=torch.float64)
    torch.manual_seed(0)  # deepinv draws its own Gaussian probes
    assert float(physics.adjointness_test(u, num_samples=4)) < 1e-13
    # the same check fails for the adjoint of the PSF alone (the gain left out): it can fail
    wrong = LightFieldPhysics(P)
    wrong.A_adjoint = lambda y, **kw: P.back_project(y[:, 0], apply_gain=False)
    assert float(wrong.adjointness_test(u, num_samples=4)) > 1e-2


def test_layout_and_background(gen):
    P = _projector(gen, background=torch.full((11, 13), 2.0, dtype=torch.float64))
    physics = LightFieldPhysics(P)
    x = torch.rand((2, 3, 11, 13), generator=gen, dtype=torch.float64)
    y = torch.rand((2, 1, 11, 13), generator=gen, dtype=torch.float64)
    assert torch.equal(physics.A(x), P.forward_project(x)[:, None])
    assert torch.equal(physics.A(x, add_background=True), P(x)[:, None])
    assert torch.equal(physics(x), P(x)[:, None])  # no noise model: the expected image
    assert torch.equal(physics.A_adjoint(y), P.back_project(y[:, 0]))
    assert physics.background is P.background
    with pytest.raises(ValueError, match=r"\(B, n_z=3, Y, X\)"):
        physics.A(x[:, :2])
    with pytest.raises(ValueError, match=r"\(B, 1, Y, X\)"):
        physics.A_adjoint(y[:, 0])
    with pytest.raises(TypeError, match="LightFieldProjector"):
        LightFieldPhysics(P.H)


def test_deepinv_mlem_is_lfdeconv_richardson_lucy(gen):
    """deepinv's MLEM on the adapter runs the same iteration as lfdeconv's RL, background and gain included."""
    P = _projector(gen, background=0.3)
    truth = torch.rand((3, 11, 13), generator=gen, dtype=torch.float64)
    image = P(truth)
    n = 15
    ours = RichardsonLucy(P, max_iter=n).reconstruct(image, init=torch.ones_like(truth)).volume
    theirs = dinv.optim.MLEM(max_iter=n, eps=1e-300)(image[None, None], LightFieldPhysics(P))
    assert theirs.shape == (1, 3, 11, 13)
    assert torch.allclose(theirs[0], ours, rtol=1e-10, atol=0)
    # and it did reconstruct: the expected image moved towards the data
    start = float((P(torch.ones_like(truth)) - image).norm())
    assert float((P(theirs[0]) - image).norm()) < 0.1 * start
