"""Frame preparation: a frame is checked once, and the flat-field division refuses what the check would refuse."""
from __future__ import annotations

import numpy as np
import pytest

from lfdeconv.config import config_from_mapping
from lfdeconv.core.errors import UserError
from lfdeconv.io import write_image
from lfdeconv.pipeline.prepare import FlatDivide, FramePrep, check_image
from lfdeconv.projector.scene import Scene


def _prep(tmp_path, image: np.ndarray, gain: np.ndarray, background: float = 10.0, **data) -> tuple[FramePrep, str]:
    path = tmp_path / "frame.tif"
    write_image(path, image.astype(np.float32), overwrite=True)
    cfg = config_from_mapping({"psf": {"file": "psf.npz"}, "data": {"images": [str(path)], **data}})
    return FramePrep(cfg, Scene(), flat_divide=FlatDivide(gain, background)), str(path)


@pytest.fixture
def calls(monkeypatch) -> list[tuple[int, ...]]:
    """The shapes :func:`prepare_image` checked."""
    from lfdeconv.reconstruct import data

    seen, real = [], data.prepare_image
    monkeypatch.setattr(data, "prepare_image", lambda image, **kw: seen.append(image.shape) or real(image, **kw))
    return seen


def test_a_frame_is_checked_once_and_divided_as_before(tmp_path, calls):
    rng = np.random.default_rng(0)
    image = rng.uniform(20.0, 40.0, (6, 8))
    gain = rng.uniform(0.5, 1.5, (6, 8))
    gain[0, 0] = 0.0  # a pixel the model leaves dark keeps the background
    prep, path = _prep(tmp_path, image, gain)
    out = prep(path, None)
    assert calls == [(6, 8)]
    expected = np.where(gain > 0, 10.0 + (image.astype(np.float32) - 10.0) / np.where(gain > 0, gain, 1.0), 10.0)
    np.testing.assert_array_equal(out, expected.astype(np.float32))


def _refusal(image, path, cfg) -> str:
    with pytest.raises(UserError) as exc:
        check_image(image, path, None, cfg)
    return str(exc.value)


def test_the_division_is_refused_as_the_full_check_refuses_it(tmp_path, calls):
    # a pixel under b (1 - gain): 10 + (4 - 10) / 0.5 = -2 after the division, though the frame is positive
    image, gain = np.full((4, 5), 30.0), np.ones((4, 5))
    image[1, 2], gain[1, 2] = 4.0, 0.5
    prep, path = _prep(tmp_path, image, gain)
    with pytest.raises(UserError) as exc:
        prep(path, None)
    divided = prep.flat_divide(image.astype(np.float32))
    assert str(exc.value) == _refusal(divided, path, prep.cfg)
    assert "holds 1 negative value(s) (minimum -2)" in str(exc.value)
    # data.clamp_negative: true lets it through, checked once
    prep, path = _prep(tmp_path, image, gain, clamp_negative=True)
    calls.clear()
    assert prep(path, None)[1, 2] == -2.0 and len(calls) == 1


@pytest.mark.parametrize("bad", [np.nan, -3.0])
def test_a_bad_pixel_the_division_would_hide_is_refused(tmp_path, bad):
    image, gain = np.full((4, 5), 30.0), np.ones((4, 5))
    image[2, 3], gain[2, 3] = bad, 0.0  # the division sets this pixel to the background
    prep, path = _prep(tmp_path, image, gain)
    with pytest.raises(UserError) as exc:
        prep(path, None)
    assert str(exc.value) == _refusal(image.astype(np.float32), path, prep.cfg)
