"""Self-supervised fine-tuning: it lowers the frame's own Poisson deviance; the deviance is 0 at a perfect fit."""
from __future__ import annotations

import pytest
import torch

from lfdeconv.core.errors import UserError
from lfdeconv.reconstruct.learned.dataset import SceneDataset
from lfdeconv.reconstruct.learned.models import UnrolledRL
from lfdeconv.reconstruct.learned.selfsupervised import finetune, poisson_deviance
from tests.reconstruct.learned.conftest import IMAGE


def test_poisson_deviance_is_zero_for_the_exact_model_and_positive_otherwise(projector):
    volume = torch.rand(2, 12, 12, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 10
    image = projector.forward_project(volume) + 2.0
    assert poisson_deviance(projector, volume, image, 2.0) == pytest.approx(0.0, abs=1e-9)
    assert poisson_deviance(projector, 1.2 * volume, image, 2.0) > 1e-3


def test_finetuning_lowers_the_frames_own_deviance(projector):
    sample = SceneDataset(projector, IMAGE, seed=5).sample(0)
    torch.manual_seed(0)
    model = UnrolledRL(projector, steps=2, channels=3)
    with torch.no_grad():
        before = poisson_deviance(projector, model(sample.image, sample.background), sample.image, sample.background)
    result = finetune(model, sample.image, sample.background, steps=5, lr=1e-2, tv=1e-4)
    with torch.no_grad():
        after = poisson_deviance(projector, model(sample.image, sample.background), sample.image, sample.background)
    assert len(result.history) == 5 and after < before and not model.training
    with pytest.raises(UserError, match="one frame"):
        finetune(model, sample.image[None])
