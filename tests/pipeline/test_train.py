"""lfdeconv.pipeline.train: the parts of ``lfdeconv train`` below the command line (the command itself is
tested end to end in tests/cli/test_train.py)."""
from __future__ import annotations

import itertools

import torch

from lfdeconv.pipeline.train import device_scenes
from lfdeconv.projector.module import LightFieldProjector
from lfdeconv.reconstruct.learned.dataset import SceneDataset


def test_scenes_moved_to_the_device_are_the_same_stream_from_any_position(gen):
    projector = LightFieldProjector(torch.rand((2, 3, 3, 7, 7), generator=gen))
    scenes = SceneDataset(projector, (12, 12), seed=3)
    moved = device_scenes(scenes, torch.device("cpu"))
    for start in (0, 5):
        plain = torch.utils.data.DataLoader(scenes.from_position(start), batch_size=2)
        there = torch.utils.data.DataLoader(moved.from_position(start), batch_size=2)
        for a, b in itertools.islice(zip(plain, there), 2):
            assert all(torch.equal(x, y) for x, y in zip(a, b))
    assert moved.from_position(5).start == 5 and scenes.start == 0 and moved.start == 0
    assert isinstance(moved, SceneDataset)
