"""assessor: the AssessEdges service in a subprocess over DDS, called by an independent rclpy client in
the test process, against the predictor's ``assess_batch`` run in-process on the same classical-backbone
prediction (the classical backbone is deterministic)."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from node_harness import Probe, start_node, stop

FRAME_IDS = [10, 11, 12, 13, 14]
STAMP = 1_700_000_000_123_456_789


@pytest.fixture(scope="module")
def tuple5():
    """A rendered 5-frame tuple, its ImageBatch and the classical backbone's BackboneOutput of it (the
    frontend's message: world frame 'cam_world', the batch's id and stamp)."""
    from geocond_core.backbones.classical import ClassicalBackbone
    from geocond_core.data.synth import render_scene
    from geocond_ros.conversions import make_header, make_image_batch, prediction_to_backbone_output

    scene = render_scene("indoor", 5, "forward", seed=3)
    batch = make_image_batch(7, FRAME_IDS, list(scene.images), scene.K, STAMP, frame_id="cam")
    pred = ClassicalBackbone()(list(scene.images), scene.K, FRAME_IDS)
    output = prediction_to_backbone_output(pred, 7, make_header(batch.header.stamp, "cam_world"), 0.5)
    return batch, output


def _predictor_edges(context, batch, output, refinement="gated", **params):
    """What the predictor publishes for (batch, output): its own model, policy and covariance model
    (a predictor node built in-process with the default parameters but ``params``), assess_batch,
    edge_array_message."""
    from rclpy.parameter import Parameter

    from geocond_ros.conversions import make_header
    from geocond_ros.edges import assess_batch, edge_array_message, uses_ba_covariance
    from geocond_ros.nodes import predictor

    node = predictor._node_class()(context, [Parameter("retain_freed_memory", value=False),
                                             *(Parameter(k, value=v) for k, v in params.items())])
    try:
        result = assess_batch(batch, output, node.model, node.policy, refinement,
                              stride=int(node.params["feature_stride"]), ba_covariance=uses_ba_covariance(node.cov_model),
                              half_samples=int(node.params["half_samples"]))
        header = make_header(output.header.stamp, output.header.frame_id)
        return edge_array_message(header, result, node.model_id, node.cov_model)
    finally:
        node.executor_.shutdown()
        node.destroy_node()


def _request(batch=None, output=None, **fields):
    """An AssessEdges request from (copies of) an ImageBatch and / or a BackboneOutput; ``fields`` override."""
    from msg_defs.srv import AssessEdges

    batch, output = copy.deepcopy(batch), copy.deepcopy(output)
    req = AssessEdges.Request()
    if batch is not None:
        req.header, req.batch_id = batch.header, batch.batch_id
        req.images, req.camera_info, req.frame_ids = list(batch.images), list(batch.camera_info), list(batch.frame_ids)
    if output is not None:
        req.backbone_output = output
    for k, v in fields.items():
        setattr(req, k, v)
    return req


class _Client:
    """The test's own rclpy node with an AssessEdges client on ``name``."""

    def __init__(self, context, proc, name="/geocond/assess_edges"):
        from msg_defs.srv import AssessEdges

        self.proc = proc
        self.probe = Probe(context, "assess_client")
        self.client = self.probe.node.create_client(AssessEdges, name)
        ok = self.probe.spin_until(self.client.service_is_ready, 60.0, proc)
        assert ok, stop(proc)[1]

    def call(self, req, timeout=120.0):
        future = self.client.call_async(req)
        assert self.probe.spin_until(future.done, timeout, self.proc), "no answer"
        return future.result()

    def close(self):
        self.probe.close()


def assert_same_edges(got, want, n_frames=5):
    """Two EdgeReliabilityArray messages carry the same assessment (floats to float32 precision)."""
    from geocond_ros.edges import edges_from_message

    assert len(got.edges) == n_frames * (n_frames - 1) // 2
    assert (got.batch_id, got.model_id, list(got.feature_names)) == (want.batch_id, want.model_id,
                                                                     list(want.feature_names))
    assert got.header.frame_id == want.header.frame_id
    assert (got.header.stamp.sec, got.header.stamp.nanosec) == (want.header.stamp.sec, want.header.stamp.nanosec)
    assert math.isclose(got.failure_threshold_deg, want.failure_threshold_deg)
    a, b = edges_from_message(got), edges_from_message(want)
    for key in ("frame_ids", "decision", "refined"):
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    for key in ("T_ff", "T_refined", "u", "g", "p_fail", "weight", "features", "covariance"):
        np.testing.assert_allclose(a[key], b[key], rtol=1e-5, atol=1e-6, err_msg=key)


def _serve_once(context, req, ros_args=(), name="/geocond/assess_edges"):
    """Start an assessor with ``ros_args``, send ``req`` from an independent client, stop the node (it must exit
    0): ``(answer, the node's diagnostics after its first answer)``."""
    proc = start_node("assessor", ros_args=(*ros_args, "-p", "diagnostics_period:=0.2"))
    client = None
    try:
        client = _Client(context, proc, name)
        resp = client.call(req)
        probe = client.probe
        probe.spin_until(lambda: probe.last_diag("/assessor").get("published") == "1", 10.0, proc)
        diag = probe.last_diag("/assessor")
    finally:
        if client is not None:
            client.close()
        rc, out = stop(proc)
    assert rc == 0, out
    return resp, diag


def test_images_through_the_service_equal_the_predictor_in_process(rclpy_context, tuple5):
    batch, output = tuple5
    # a remapped service name: the node serves whatever name the launch gives it
    resp, diag = _serve_once(rclpy_context, _request(batch), ("-r", "/geocond/assess_edges:=/slam/verify_loop"),
                             "/slam/verify_loop")
    assert resp.success, resp.message
    assert resp.backbone_time > 0 and resp.assessment_time > 0
    # refinement gated: bundle adjustment ran where an edge is REFINE; the answer and the diagnostics say so
    n_refined = sum(e.refined for e in resp.edges.edges)
    if any(e.decision == e.REFINE for e in resp.edges.edges):
        assert resp.message.startswith(f"refinement: {n_refined} of 10 edges refined"), resp.message
        assert diag["last_refinement"].startswith(f"batch 7: {n_refined} of 10 edges refined"), diag
    else:
        assert resp.message == "" and "last_refinement" not in diag, (resp.message, diag)
    assert diag["refinement_failures"] == "0", diag
    want = _predictor_edges(rclpy_context, batch, output)
    assert resp.edges.header.frame_id == "cam_world" and resp.edges.batch_id == 7
    pairs = [(e.frame_i, e.frame_j) for e in resp.edges.edges]
    assert pairs == [(FRAME_IDS[i], FRAME_IDS[j]) for i in range(5) for j in range(i + 1, 5)]
    assert_same_edges(resp.edges, want)


def test_the_half_samples_parameter_sets_the_refined_edges_variances(rclpy_context, tuple5):
    """``half_samples`` (default ``control.half_samples.HALF_SAMPLES``) is how many halves the refined edges'
    half-sample variances come from: the answer equals the predictor's with the same value, and its
    refined edges' covariances differ from those of the default."""
    from geocond_core.control.half_samples import MIN_HALF_SAMPLES
    from geocond_ros.edges import edges_from_message

    batch, output = tuple5
    resp, _ = _serve_once(rclpy_context, _request(batch), ("-p", f"half_samples:={MIN_HALF_SAMPLES}",
                                                           "-p", "refinement:=always"))
    assert resp.success, resp.message
    assert_same_edges(resp.edges, _predictor_edges(rclpy_context, batch, output, "always", half_samples=MIN_HALF_SAMPLES))
    few, default = edges_from_message(resp.edges), edges_from_message(_predictor_edges(rclpy_context, batch, output,
                                                                                       "always"))
    assert few["refined"].all() and np.array_equal(few["refined"], default["refined"])
    np.testing.assert_allclose(few["T_refined"], default["T_refined"], rtol=1e-5, atol=1e-6)
    assert not np.allclose(few["covariance"], default["covariance"], rtol=1e-3)


def test_backbone_output_path_runs_no_backbone(rclpy_context, tuple5):
    batch, output = tuple5
    proc = start_node("assessor", ros_args=("-p", "diagnostics_period:=0.2"))
    client = None
    try:
        client = _Client(rclpy_context, proc)
        alone = client.call(_request(output=output))  # a SLAM stack's own backbone output, no images
        with_ids = client.call(_request(output=output, frame_ids=FRAME_IDS))
        both = client.call(_request(batch, output))  # images too: they serve the refinement only
    finally:
        if client is not None:
            client.close()
        rc, out = stop(proc)
    assert rc == 0, out
    for resp in (alone, with_ids, both):
        assert resp.success, resp.message
        assert resp.backbone_time == 0.0
    # without images nothing can be refined: the predictor with refinement off
    assert_same_edges(alone.edges, _predictor_edges(rclpy_context, batch, output, refinement="off"))
    assert_same_edges(with_ids.edges, alone.edges)
    assert not any(e.refined for e in alone.edges.edges)
    refine_wanted = any(e.decision == e.REFINE for e in alone.edges.edges)
    assert ("refinement skipped" in alone.message) == refine_wanted
    assert_same_edges(both.edges, _predictor_edges(rclpy_context, batch, output))


def test_bad_requests_are_refused_by_field_and_the_node_keeps_serving(rclpy_context, tuple5):
    from geocond_ros.conversions import make_image_batch

    batch, output = tuple5
    nan_K = _request(batch)
    nan_K.camera_info[1].k[0] = float("nan")
    bad_encoding = _request(batch)
    bad_encoding.images[2].encoding = "mono16"
    bad_output = _request(output=output)
    bad_output.backbone_output.intrinsics = list(output.intrinsics)[:9]
    no_K = _request(make_image_batch(7, FRAME_IDS, [np.zeros((24, 32, 3), np.uint8)] * 5, None, STAMP))
    bad = [
        (_request(), "request: empty"),
        (_request(batch, camera_info=list(batch.camera_info)[:3]), "request.camera_info: length 3, expected 0 or S = 5"),
        (nan_K, "request.camera_info[1].k: non-finite"),
        (bad_encoding, "request.images[2].encoding: 'mono16'"),
        (bad_output, "request.backbone_output.intrinsics: length 9, expected 45"),
        (no_K, "request.camera_info: empty, but backbone 'classical' needs the intrinsics"),
        (_request(output=output, frame_ids=[1, 2, 3, 4, 5]), "request.frame_ids: [1, 2, 3, 4, 5] do not match"),
    ]
    proc = start_node("assessor", ros_args=("-p", "diagnostics_period:=0.2"))
    client = None
    try:
        client = _Client(rclpy_context, proc)
        refused = [client.call(req) for req, _ in bad]
        good = client.call(_request(output=output))
        probe = client.probe
        probe.spin_until(lambda: probe.last_diag("/assessor").get("published") == "1", 10.0, proc)
        diag = probe.last_diag("/assessor")
    finally:
        if client is not None:
            client.close()
        rc, out = stop(proc)
    assert rc == 0, out
    for resp, (_, needle) in zip(refused, bad):
        assert not resp.success and needle in resp.message, (needle, resp.message)
        assert len(resp.edges.edges) == 0
    assert good.success, good.message
    assert len(good.edges.edges) == 10
    assert diag["received"] == str(len(bad) + 1) and diag["rejected"] == str(len(bad)), diag
    assert diag["published"] == "1" and diag["dropped"] == "0", diag
    assert diag["backbone"] == "classical" and diag["last_rejection"].startswith("request.frame_ids"), diag
    # the shipped covariance file beside the default checkpoint: refined edges get BA's half-sample variances
    assert diag["covariance"] == "learned; refined edges: bundle adjustment's half-sample variances", diag


@pytest.mark.parametrize("args,ros_args,needle", [
    (("--backbone", "vggt"), (), "weights: backbone 'vggt' needs"),
    (("--model", "/nonexistent/model.pt"), (), "does not exist"),
    ((), ("-p", "feature_stride:=0"), "feature_stride: must be"),
    ((), ("-p", "half_samples:=3"), "half_samples: must be"),
])
def test_bad_parameters_exit_2(args, ros_args, needle):
    proc = start_node("assessor", *args, ros_args=ros_args)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 2, out
    assert needle in out
