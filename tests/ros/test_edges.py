"""geocond_ros.edges: the CDR the predictor publishes is the EdgeReliabilityArray message, field by field."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from geocond_core.geometry import axis_angle_to_matrix, make_se3
from geocond_core.learn.head import load_checkpoint
from geocond_core.prediction import Prediction
from geocond_core.control.decisions import DecisionPolicy
from geocond_ros.conversions import make_header, make_image_batch, prediction_to_backbone_output
from geocond_ros.edges import BatchInputError, assess_batch, edge_array_cdr, edge_array_message
from geocond_ros.nodes.predictor import DEFAULT_MODEL
from geocond_ros.typestore import decode_cdr

TYPE = "msg_defs/msg/EdgeReliabilityArray"


@pytest.fixture(scope="module")
def result():
    """One assessed 4-frame batch (refinement off)."""
    S, H, W = 4, 30, 40
    rng = np.random.default_rng(3)
    R = axis_angle_to_matrix(np.tile([0.0, 1.0, 0.0], (S, 1)), np.linspace(0, 12, S))
    T = make_se3(R, np.stack([np.linspace(0, 0.6, S), np.zeros(S), np.zeros(S)], 1))
    T[0] = np.eye(4)
    K = np.array([[40.0, 0, (W - 1) / 2], [0, 40.0, (H - 1) / 2], [0, 0, 1]])
    pred = Prediction.from_arrays(T, K, rng.uniform(2.0, 4.0, (S, H, W)).astype(np.float32),
                                  confidence=rng.uniform(0, 1, (S, H, W)).astype(np.float32),
                                  frame_ids=np.arange(S) + 2**40, backbone="test")
    ib = make_image_batch(7, pred.frame_ids, [np.zeros((H, W, 3), np.uint8)] * S, K, 0)
    bo = prediction_to_backbone_output(pred, 7, make_header(0, "world"), 0.0)
    model = load_checkpoint(DEFAULT_MODEL)
    return assess_batch(ib, bo, model, DecisionPolicy().for_model(model), "off", stride=2), model.model_id


def _same(x, y, path="msg"):
    """Recursive equality of rosbags-decoded messages (NaN equals NaN)."""
    if dataclasses.is_dataclass(x):
        assert type(x) is type(y), path
        for f in dataclasses.fields(x):
            _same(getattr(x, f.name), getattr(y, f.name), f"{path}.{f.name}")
    elif isinstance(x, (list, tuple)):
        assert len(x) == len(y), path
        for k, (a, b) in enumerate(zip(x, y)):
            _same(a, b, f"{path}[{k}]")
    elif isinstance(x, np.ndarray):
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y, equal_nan=True), path
    elif isinstance(x, float):
        assert x == y or (np.isnan(x) and np.isnan(y)), (path, x, y)
    else:
        assert x == y, (path, x, y)


def _variants(res):
    """The assessed batch, one with refined edges (other poses), and one without calibration (NaN)."""
    a = res.assessment
    refined = np.arange(len(a.u)) % 2 == 0
    T_ref = a.T_ff.copy()
    T_ref[refined, :3, 3] *= -0.5
    T_ref[refined, :3, :3] = axis_angle_to_matrix(np.tile([1.0, 0.0, 0.0], (int(refined.sum()), 1)), 30.0)
    nan_p = dataclasses.replace(a, p_fail=np.full(len(a.u), np.nan))
    return [res, dataclasses.replace(res, T_refined=T_ref, refined=refined), dataclasses.replace(res, assessment=nan_p)]


@pytest.mark.parametrize("frame_id", ["", "w", "world", "odom_frame_é", "x" * 13])
def test_cdr_decodes_to_the_edge_array_message(result, frame_id):
    """``edge_array_cdr`` decodes (with rosbags and with rclpy) to exactly the fields of
    ``edge_array_message``, whatever the string lengths before the records (alignment)."""
    from rclpy.serialization import deserialize_message, serialize_message

    from msg_defs.msg import EdgeReliabilityArray

    res, model_id = result
    for k, r in enumerate(_variants(res)):
        header = make_header(1_700_000_000_123_456_789 + k, frame_id)
        ref = decode_cdr(bytes(serialize_message(edge_array_message(header, r, model_id + "+" * k))), TYPE)
        data = edge_array_cdr(header, r, model_id + "+" * k)
        assert isinstance(data, bytes) and len(data) % 4 == 0
        _same(decode_cdr(data, TYPE), ref)
        # rclpy reads the same bytes into the same message (what a subscriber of the topic gets)
        _same(decode_cdr(bytes(serialize_message(deserialize_message(data, EdgeReliabilityArray))), TYPE), ref)
    assert len(ref.edges) == 6 and ref.edges[0].frame_i == 2**40


def test_cdr_refuses_a_non_finite_pose_like_the_message(result):
    res, model_id = result
    T = res.T_refined.copy()
    T[1, 0, 3] = np.nan
    bad = dataclasses.replace(res, T_refined=T)
    header = make_header(0, "world")
    for build in (edge_array_message, edge_array_cdr):
        with pytest.raises(BatchInputError, match="non-finite relative pose"):
            build(header, bad, model_id)


def test_refined_edges_carry_bundle_adjustments_own_covariance():
    """refinement "always" with ba_covariance (the shipped file's source, the half-sample variances): the
    refined edges get BA's variances, and a covariance model with ba_scales publishes them (times the
    scales) for those edges, the learned covariance for the others; without ba_covariance nothing changes.
    The nodes' diagnostics name the source."""
    from geocond_core.backbones.classical import ClassicalBackbone
    from geocond_core.control.covariance import load_covariance_model, sidecar_path
    from geocond_core.data.synth import render_scene
    from dataclasses import replace

    from geocond_ros.edges import covariance_source, edge_covariances, uses_ba_covariance

    seq = render_scene("indoor", 4, "mixed", 11, 160, 120)
    pred = ClassicalBackbone()(list(seq.images), seq.K, np.arange(4) + 10)
    ib = make_image_batch(3, pred.frame_ids, list(seq.images), seq.K, 0)
    bo = prediction_to_backbone_output(pred, 3, make_header(0, "world"), 0.0)
    model = load_checkpoint(DEFAULT_MODEL)
    cov_model = load_covariance_model(sidecar_path(DEFAULT_MODEL), model.model_id)
    assert uses_ba_covariance(cov_model) == "half_sample" and uses_ba_covariance(None) is None
    assert covariance_source(cov_model) == "learned; refined edges: bundle adjustment's half-sample variances"
    assert covariance_source(replace(cov_model, ba_source="hessian")).endswith("bundle adjustment's Hessian")
    assert covariance_source(replace(cov_model, ba_scales=None)) == "learned"
    assert covariance_source(None) == "u-derived fallback"
    policy = DecisionPolicy().for_model(model)
    plain = assess_batch(ib, bo, model, policy, "always", stride=2)
    res = assess_batch(ib, bo, model, policy, "always", stride=2, ba_covariance=uses_ba_covariance(cov_model))
    assert np.isnan(plain.ba_var).all() and np.array_equal(plain.T_refined, res.T_refined)
    has = np.isfinite(res.ba_var).all(1)
    assert has.any() and not (has & ~res.refined).any() and (res.ba_var[has] > 0).all()
    C = edge_covariances(res, cov_model).reshape(-1, 6, 6)
    C0 = edge_covariances(plain, cov_model).reshape(-1, 6, 6)
    np.testing.assert_allclose(np.diagonal(C[has][:, 3:, 3:], axis1=1, axis2=2),
                               res.ba_var[has, :3] * cov_model.ba_scales["rotation"], rtol=1e-12)
    np.testing.assert_array_equal(C[~has], C0[~has])
    assert not np.allclose(C[has], C0[has])
    # what bundle adjustment did, for the nodes' diagnostics
    n = int(res.refined.sum())
    assert res.refinement == f"{n} of {len(res.refined)} edges refined" and not res.refinement_failed
    off = assess_batch(ib, bo, model, policy, "off", stride=2)
    assert off.refinement == "" and not off.refinement_failed and not off.refined.any()


def test_record_refinement_names_the_batch_and_counts_failures(result):
    from geocond_ros.diagnostics import NodeHealth
    from geocond_ros.edges import record_refinement, refinement_summary

    res = result[0]
    health = NodeHealth("predictor")
    record_refinement(health, res)  # BA did not run: nothing recorded
    assert health.value("last_refinement") == "" and health.value("refinement_failures") == ""
    assert refinement_summary(np.array([True, False, True]), "") == "2 of 3 edges refined"
    failed = dataclasses.replace(res, refinement=refinement_summary(np.zeros(3, bool), "nothing to adjust"),
                                 refinement_failed=True)
    record_refinement(health, failed)
    record_refinement(health, failed)
    assert health.value("last_refinement") == f"batch {res.batch_id}: 0 of 3 edges refined: nothing to adjust"
    assert health.value("refinement_failures") == "2"
    record_refinement(health, dataclasses.replace(res, refinement="3 of 3 edges refined"))
    assert health.value("last_refinement").endswith(": 3 of 3 edges refined")
    assert health.value("refinement_failures") == "2"
