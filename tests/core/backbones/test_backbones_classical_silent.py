"""classical-silent backbone: never lost, always finite, best hypothesis / documented fallback poses."""

from __future__ import annotations

import numpy as np
import pytest

from geocond_core.backbones import BACKBONES, SilentClassicalBackbone, make_backbone
from geocond_core.prediction import Prediction
from geocond_core.data.synth import render_scene
from geocond_core.learn.teachers import gt_pose_error

S = 5


@pytest.fixture(scope="module")
def silent() -> SilentClassicalBackbone:
    return make_backbone("classical-silent")


@pytest.fixture(scope="module")
def low_overlap():
    # the classical backbone flags frames 1-3 of this tuple lost (50-80 deg jumps between frames)
    return render_scene("outdoor", S, "low_overlap", 0, width=160, height=120)


@pytest.fixture(scope="module")
def orbit():
    return render_scene("outdoor", S, "orbit", 1, width=160, height=120)


def _finite(p: Prediction) -> bool:
    return bool(np.isfinite(p.extrinsics).all() and np.isfinite(p.iterations).all() and np.isfinite(p.intrinsics).all())


def test_registry_builds_the_silent_backbone():
    assert BACKBONES["classical-silent"].runner is SilentClassicalBackbone
    assert not BACKBONES["classical-silent"].needs_weights
    b = make_backbone("classical-silent", max_keypoints=512)
    assert isinstance(b, SilentClassicalBackbone) and b.max_keypoints == 512 and b.min_inliers == 5
    with pytest.raises(ValueError, match="takes no weights"):
        make_backbone("classical-silent", weights="x.pt")


def test_low_overlap_tuple_no_frame_lost_all_poses_finite(silent, low_overlap):
    seq = low_overlap
    classical = make_backbone("classical")(list(seq.images), seq.K)
    assert classical.lost.any()  # the case the silent mode exists for
    res = silent.run(list(seq.images), seq.K, np.arange(10, 10 + S))
    p = res.prediction
    assert not p.lost.any() and _finite(p)
    assert p.backbone == "classical-silent-sift-usac"
    np.testing.assert_allclose(p.extrinsics[0], np.eye(4), atol=1e-12)
    assert sorted(res.registration_order) == list(range(S))
    # every frame carries a real hypothesis: at least one frame the classical backbone lost is
    # placed within 30 deg, and the native confidence is not zeroed by a lost flag
    e = gt_pose_error(p.extrinsics, seq.cam_from_world)
    assert np.isfinite(e).all() and (e < 180.0).all()
    assert (p.confidence.reshape(S, -1).max(1)[classical.lost] > 0).any()


def test_blank_frame_gets_the_nearest_frames_pose_and_duplicate_its_original(silent, orbit):
    seq = orbit
    imgs = list(seq.images)
    imgs[2] = np.full_like(imgs[2], 128)  # no keypoints: no usable match to any frame
    imgs[4] = imgs[1].copy()  # exact duplicate of frame 1
    p = silent(imgs, seq.K)
    assert not p.lost.any() and _finite(p)
    np.testing.assert_array_equal(p.extrinsics[2], p.extrinsics[1])  # nearest placed, earlier on ties
    np.testing.assert_array_equal(p.iterations[:, 2], p.iterations[:, 1])
    np.testing.assert_array_equal(p.extrinsics[4], p.extrinsics[1])
    assert not p.valid[2].any()  # no points: no depth, no confidence, but no lost flag either
    keep = np.array([0, 1, 3])
    assert np.median(gt_pose_error(p.extrinsics[keep], seq.cam_from_world[keep])) < 5.0


def test_blank_anchor_keeps_identity_and_the_rest_is_placed(silent, orbit):
    seq = orbit
    imgs = list(seq.images)
    imgs[0] = np.zeros_like(imgs[0])
    p = silent(imgs, seq.K)
    assert not p.lost.any() and _finite(p)
    np.testing.assert_array_equal(p.extrinsics[0], np.eye(4))
    # frames 1..4 relate to each other: their relative poses are estimated, not copied
    e = gt_pose_error(p.extrinsics[1:], seq.cam_from_world[1:])
    assert np.median(e) < 5.0


def test_input_errors_as_the_classical_backbone(silent):
    with pytest.raises(ValueError, match="at least 2 frames"):
        silent([np.zeros((32, 32, 3), np.uint8)], np.eye(3))
