"""Degenerate geometry (issue 9): finite features with the meaning documented in
:mod:`geocond_core.learn.features` ("Degenerate geometry"), finite head outputs, never NaN fed to the head.

Cases: all cameras identical, collinear centres (forward motion), points at infinity, a single
valid pixel, a frame with no valid pixel, zero translation; and the float64 range limit
(refused with a ``ValueError`` naming the features) and absurd-but-finite features (saturated
by the head, :data:`geocond_core.learn.head.INPUT_CLIP`).
"""

from __future__ import annotations

import numpy as np
import pytest

from geocond_core import geometry as g
from geocond_core.learn.features import FEATURE_NAMES, conditioning_features, pose_encoding
from geocond_core.learn.head import INPUT_CLIP, load_checkpoint
from geocond_core.prediction import Prediction
from geocond_core.learn.head import DEFAULT_MODEL

COL = {n: k for k, n in enumerate(FEATURE_NAMES)}
H, W = 24, 32
K = np.array([[28.0, 0.0, (W - 1) / 2], [0.0, 28.0, (H - 1) / 2], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def model():
    return load_checkpoint(DEFAULT_MODEL)


def _features(pred: Prediction, model) -> np.ndarray:
    """phi of all pairs; asserts finiteness of phi, psi and of every head output."""
    pairs, phi = conditioning_features(pred, stride=2)
    assert np.isfinite(phi).all(), phi
    psi = pose_encoding(g.relative_poses(pred.extrinsics, pairs))
    assert np.isfinite(psi).all(), psi
    out = model.predict(phi, psi)
    for name in ("uncertainty", "gate"):
        assert np.isfinite(getattr(out, name)).all(), (name, getattr(out, name))
    return phi


def _pred(E: np.ndarray, depth: np.ndarray, valid: np.ndarray | None = None) -> Prediction:
    return Prediction.from_arrays(E, K, depth, np.full(depth.shape, 0.7), valid)


def _forward_poses(S: int, step: float) -> np.ndarray:
    """Cameras on the z axis, all looking along +z: collinear centres, pure forward motion."""
    E = np.tile(np.eye(4), (S, 1, 1))
    E[:, 2, 3] = -step * np.arange(S)  # c = -R^T t = (0, 0, step * k)
    return E


def test_all_cameras_identical_no_parallax_at_all(model):
    E = np.tile(g.look_at(np.zeros((1, 3)), np.array([[0.0, 0.0, 5.0]])), (4, 1, 1))
    D = np.full((4, H, W), 5.0)
    phi = _features(_pred(E, D), model)
    np.testing.assert_allclose(phi[:, [COL["parallax"], COL["baseline"], COL["rel_rotation"],
                                       COL["head_corr_rot"], COL["head_corr_trans"]]], 0.0, atol=1e-6)
    np.testing.assert_allclose(phi[:, COL["covisibility"]], 1.0)  # equal depth maps agree everywhere
    np.testing.assert_allclose(phi[:, COL["native_conf"]], -0.7)


def test_collinear_centres_forward_motion_small_positive_parallax(model):
    E = _forward_poses(4, 0.2)
    D = np.stack([np.full((H, W), 5.0 - 0.2 * k) for k in range(4)])  # fronto-parallel wall at z = 5
    phi = _features(_pred(E, D), model)
    assert (phi[:, COL["parallax"]] > 0).all() and (phi[:, COL["parallax"]] < 5).all(), phi[:, COL["parallax"]]
    assert (phi[:, COL["baseline"]] > 0).all()
    np.testing.assert_allclose(phi[:, COL["rel_rotation"]], 0.0, atol=1e-6)


def test_points_at_infinity_parallax_and_baseline_vanish(model):
    E = _forward_poses(3, 0.3)
    E[:, 0, 3] = -0.3 * np.arange(3)  # sideways too
    D = np.full((3, H, W), 1e30)
    phi = _features(_pred(E, D), model)
    np.testing.assert_allclose(phi[:, [COL["parallax"], COL["baseline"]]], 0.0, atol=1e-12)
    np.testing.assert_allclose(phi[:, COL["covisibility"]], 1.0)


def test_a_single_valid_pixel(model):
    E = _forward_poses(2, 0.0)
    E[1, 0, 3] = -0.1
    D = np.full((2, H, W), 4.0)
    valid = np.zeros((2, H, W), bool)
    valid[:, 12, 16] = True  # on the stride-2 grid, near the principal point
    phi_on = _features(_pred(E, D, valid), model)
    assert 0 <= phi_on[0, COL["covisibility"]] <= 1 and phi_on[0, COL["parallax"]] >= 0
    valid[:] = False
    valid[:, 13, 17] = True  # off the stride-2 grid: no sampled point at all
    phi_off = _features(_pred(E, D, valid), model)
    assert phi_off[0, COL["parallax"]] == 0 and phi_off[0, COL["covisibility"]] == 0
    assert phi_off[0, COL["native_conf"]] == 0  # no valid sampled pixel: a = 0 for both frames


def test_a_frame_without_valid_pixels_and_a_tuple_without_any(model):
    E = _forward_poses(3, 0.0)
    E[:, 0, 3] = -0.2 * np.arange(3)
    D = np.full((3, H, W), 4.0)
    valid = np.ones((3, H, W), bool)
    valid[1] = False
    phi = _features(_pred(E, D, valid), model)
    with_1 = [0, 2]  # pairs (0, 1), (1, 2) in all_pairs order (0,1), (0,2), (1,2)
    assert (phi[with_1, COL["parallax"]] == 0).all() and (phi[with_1, COL["covisibility"]] == 0).all()
    assert phi[1, COL["covisibility"]] > 0.5
    phi_none = _features(_pred(E, D, np.zeros_like(valid)), model)  # baseline: centre-distance fallback
    # centres at x = 0, 0.2, 0.4: distances 0.2, 0.4, 0.2 over their mean 0.8 / 3
    np.testing.assert_allclose(phi_none[:, COL["baseline"]], np.array([0.2, 0.4, 0.2]) / (0.8 / 3), rtol=1e-9)
    phi_same = _features(_pred(np.tile(np.eye(4), (3, 1, 1)), D, np.zeros_like(valid)), model)
    assert (phi_same[:, COL["baseline"]] == 0).all()


def test_zero_translation_encodes_a_zero_direction():
    psi = pose_encoding(np.eye(4)[None])
    np.testing.assert_array_equal(psi, [[0, 0, 0, 1, 0, 0, 0]])


def test_beyond_the_float64_range_is_refused_with_the_features_named():
    E = _forward_poses(2, 0.0)
    E[1, 0, 3] = -1e200  # depth is float32 (<= 3.4e38); translations are float64
    with pytest.raises(ValueError, match=r"non-finite conditioning features \[.*'baseline'.*\] for pairs \[\[0, 1\]\]"):
        conditioning_features(_pred(E, np.full((2, H, W), 4.0)))


def test_absurd_but_finite_features_saturate_the_head(model):
    phi = np.array([[1e3, 0.5, 1e29, 90.0, 0.0, 0.0, -0.5], [5.0, 0.5, 0.3, 10.0, 0.1, 1.0, -0.5]])
    psi = np.tile([1.0, 0, 0, 0, 1.0, 0, 0], (2, 1))
    x = model.inputs(phi, psi).numpy()
    assert np.abs(x).max() == np.float32(INPUT_CLIP)  # the baseline of 1e29 saturates ...
    assert np.abs(x[1]).max() < 100  # ... real values are untouched
    out = model.predict(phi, psi)
    assert np.isfinite(out.uncertainty).all() and np.isfinite(out.gate).all()
    with pytest.raises(ValueError, match=r"non-finite head inputs in \['baseline'\]"):
        model.inputs(np.where(np.arange(7) == 2, np.nan, phi), psi)
