"""geocond_core.control.keyframes: the keyframe policies."""

from __future__ import annotations

import numpy as np
import pytest

from geocond_core.control.keyframes import KeyframeSelector, grey_thumbnail


def test_selector_rejects_bad_parameters():
    with pytest.raises(ValueError, match="keyframe_policy"):
        KeyframeSelector("sometimes")
    with pytest.raises(ValueError, match="keyframe_every"):
        KeyframeSelector("every_k", every=0)
    with pytest.raises(ValueError, match="min_motion"):
        KeyframeSelector("motion", min_motion=float("nan"))
    with pytest.raises(ValueError, match="motion_thumbnail"):
        KeyframeSelector("motion", thumbnail=3)


def test_selector_policies():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    b = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    every = KeyframeSelector("every_k", every=3)
    assert [every(a) for _ in range(7)] == [True, False, False, True, False, False, True]
    motion = KeyframeSelector("motion", min_motion=5.0, thumbnail=16)
    near = np.clip(a.astype(int) + 2, 0, 255).astype(np.uint8)  # mean |diff| <= 2 grey levels
    assert [motion(x) for x in (a, a, near, b, b, a)] == [True, False, False, True, False, True]
    # the difference is taken against the last *keyframe*, not the previous frame
    drift = KeyframeSelector("motion", min_motion=3.0, thumbnail=16)
    flat = [np.full((48, 64, 3), v, np.uint8) for v in (100, 102, 104, 106)]
    assert [drift(x) for x in flat] == [True, False, True, False]


def test_thumbnail_is_an_area_average_of_the_grey_image():
    rgb = np.zeros((4, 8, 3), np.uint8)
    rgb[:, 4:] = 90  # right half grey 90
    thumb = grey_thumbnail(rgb, 2)
    assert thumb.shape == (1, 2) and thumb.dtype == np.float32
    assert np.allclose(thumb, [[0.0, 90.0]])
    assert grey_thumbnail(rgb, 100).shape == (4, 8)  # never wider than the image
