"""The live node graph on the bundled bag == ``geocond eval BAG`` offline, edge by edge.

Real processes over DDS on loopback: predictor and pose_graph nodes, the bag player, a recorder,
and a plain rclpy subscriber in this process written as a SLAM stack would write it.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy

from graph_helpers import BAG, NodeProcess

N_BATCHES = 18  # 3 streams x 6 tuples (bags/generate.py)


@pytest.fixture(scope="module")
def live_run(tmp_path_factory, module_ros_domain):
    """Run the graph once on the bag; returns (edge arrays, pose-graph estimates, recorded bag path, the
    predictor's diagnostics statuses)."""
    from diagnostic_msgs.msg import DiagnosticArray
    from msg_defs.msg import EdgeReliabilityArray, PoseGraphEstimate
    from rclpy.context import Context

    from geocond_ros.qos import diagnostics_qos

    ctx = Context()
    rclpy.init(context=ctx, domain_id=module_ros_domain)
    node = rclpy.create_node("slam_stack", context=ctx)
    edges: list = []
    estimates: list = []
    qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(EdgeReliabilityArray, "/geocond/edges", edges.append, qos)
    node.create_subscription(PoseGraphEstimate, "/geocond/pose_graph", estimates.append, qos)
    statuses: list = []
    node.create_subscription(DiagnosticArray, "/diagnostics",
                             lambda m: statuses.extend(s for s in m.status if s.name.endswith("predictor")),
                             diagnostics_qos())
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    rec_dir = tmp_path_factory.mktemp("rec") / "outputs"
    procs = []
    try:
        # inputs deep enough for the whole rate-0 replay: a KEEP_LAST reader acknowledges a sample on
        # arrival, so the player's flow control cannot keep a burst from overwriting untaken samples
        # while the predictor's executor waits for the GIL (bundle adjustment holds it for up to 0.2 s)
        pred = NodeProcess("predictor", "--refinement", "always", "--ros-args", "-p", "qos_depth:=64")
        graph = NodeProcess("pose_graph")
        rec = NodeProcess("recorder", "--output", str(rec_dir), "--topic",
                          "/geocond/edges:msg_defs/msg/EdgeReliabilityArray",
                          "/geocond/pose_graph:msg_defs/msg/PoseGraphEstimate")
        procs = [pred, graph, rec]
        pred.wait_for("ready")
        graph.wait_for("ready")
        rec.wait_for("recording /geocond/edges")
        # outputs are volatile: every subscriber (this node, the recorder) must be matched first
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not (
                node.count_publishers("/geocond/edges") >= 1 and node.count_publishers("/geocond/pose_graph") >= 1
                and node.count_subscribers("/geocond/edges") >= 3 and node.count_subscribers("/geocond/pose_graph") >= 2):
            ex.spin_once(timeout_sec=0.1)  # edges: this node, the recorder, pose_graph; estimates: this node, recorder
        time.sleep(0.5)
        player = NodeProcess("bag_player", "--bag", str(BAG), "--rate", "0", "--wait-for-subscribers", "1",
                             "--topics", "/geocond/image_batch", "/geocond/backbone_output")
        procs.append(player)
        deadline = time.monotonic() + 180
        while (len(edges) < N_BATCHES or len(estimates) < N_BATCHES) and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.1)
        n_seen = len(statuses)
        deadline = time.monotonic() + 10  # one more report of the predictor's, after the last batch
        while len(statuses) <= n_seen and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.1)
        assert player.stop(timeout=60) == 0, player.output()
        time.sleep(1.5)  # let the recorder take the last arrays
        assert rec.stop() == 0, rec.output()
        for p in (pred, graph):
            p.stop()
    finally:
        for p in procs:
            if p.proc.poll() is None:
                p.proc.kill()
        ex.shutdown()
        node.destroy_node()
        ctx.try_shutdown()
    return edges, estimates, rec_dir, statuses


def test_one_edge_array_per_batch_and_a_pose_graph_estimate(live_run):
    edges, estimates, *_ = live_run
    assert sorted(m.batch_id for m in edges) == list(range(N_BATCHES))
    assert all(len(m.edges) == 10 for m in edges)  # S = 5: all 10 pairs
    assert len(estimates) >= N_BATCHES
    last = estimates[-1]
    assert len(last.frame_ids) == len(last.world_from_camera) == len(last.node_residual_deg) > 10
    assert last.solver == "chordal_lm" and last.edges_used > 0


def test_slam_subscriber_decodes_the_edges(live_run):
    edges, *_ = live_run
    m = edges[0]
    assert m.feature_names[0] == "parallax" and m.failure_threshold_deg == pytest.approx(30.0)
    e = m.edges[0]
    q = e.ff_j_from_i.rotation
    assert abs(q.x**2 + q.y**2 + q.z**2 + q.w**2 - 1) < 1e-6
    cov = np.array(e.covariance).reshape(6, 6)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    assert e.decision in (e.KEEP, e.REFINE, e.PRUNE, e.REQUEST_VIEWS)
    assert len(e.features) == 7 and 0.0 <= e.gate <= 1.0
    # refinement "always": every edge whose frames bundle adjustment placed is refined
    assert sum(x.refined for m in edges for x in m.edges) > 0.5 * sum(len(m.edges) for m in edges)


def test_predictor_diagnostics_say_what_bundle_adjustment_did(live_run):
    edges, _, _, statuses = live_run
    assert statuses, "no diagnostics from the predictor"
    values = {v.key: v.value for v in statuses[-1].values}
    batch = int(values["last_refinement"].split(":")[0].removeprefix("batch "))  # the last one it processed
    n = sum(e.refined for e in next(m for m in edges if m.batch_id == batch).edges)
    assert values["last_refinement"].startswith(f"batch {batch}: {n} of 10 edges refined"), values
    assert values["refinement_failures"] == str(sum(not any(e.refined for e in m.edges) for m in edges)), values


def test_recording_reopens_with_rosbags_and_mcap(live_run):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.rosbag2 import Reader

    from geocond_ros.typestore import project_typestore

    _, _, rec_dir, _ = live_run
    store = project_typestore()
    with Reader(rec_dir) as r:
        arrays = [store.deserialize_cdr(bytes(d), c.msgtype) for c, _, d in r.messages()
                  if c.topic == "/geocond/edges"]
    assert sorted(a.batch_id for a in arrays) == list(range(N_BATCHES))
    with open(next(rec_dir.glob("*.mcap")), "rb") as f:
        ids = [dec.batch_id for _, _, _, dec in make_reader(f, decoder_factories=[DecoderFactory()])
               .iter_decoded_messages(topics=["/geocond/edges"])]
    assert sorted(ids) == list(range(N_BATCHES))


@pytest.fixture(scope="module")
def offline_run():
    """``geocond eval BAG --refinement always``'s computation (:func:`geocond_ros.offline.evaluate_bag`)."""
    from geocond_core.learn.head import load_checkpoint
    from geocond_ros.nodes.predictor import DEFAULT_MODEL
    from geocond_ros.offline import evaluate_bag

    return evaluate_bag(BAG, load_checkpoint(DEFAULT_MODEL), refinement="always")


def test_the_summarys_geocond_row_is_what_the_pose_graph_node_fused(live_run, offline_run):
    """The summary's GeoCond-weighted line scores the rotations the live pose_graph node published: its last
    estimate, scored as the summary scores every method (each stream its own gauge, the largest component
    localised, every other frame 180 deg), has the same per-frame median and coverage. Before the summary
    fused the rotation the node fuses (refined for REFINE edges), its median here was 0.28 deg, the node's 0.06."""
    from geocond_core.evaluation.rotation_errors import UNLOCALISED_DEG, coverage_summary, robust_gauge_errors
    from geocond_core.geometry import quat_to_matrix

    _, estimates, *_ = live_run
    offline = offline_run
    last = estimates[-1]
    ids = np.array(last.frame_ids, np.int64)
    R_wc = quat_to_matrix(np.array([[q.x, q.y, q.z, q.w] for q in last.world_from_camera]))
    comp = np.array(last.component, np.int64)
    frames = np.unique(offline.edges["frame_ids"])
    err = {int(f): UNLOCALISED_DEG for f in frames}
    for stream in np.unique(frames // 1000):  # bags/generate.py: stream k's frame ids start at 1000 k
        mine = ids // 1000 == stream
        if not mine.any():
            continue
        largest = np.bincount(comp[mine]).argmax()
        m = mine & (comp == largest)
        gt = np.stack([np.linalg.inv(offline.gt[int(f)])[:3, :3] for f in ids[m]])
        for f, e in zip(ids[m], robust_gauge_errors(R_wc[m], gt)):
            err[int(f)] = float(e)
    node = coverage_summary(np.array(list(err.values())))
    row = offline.summary["rotation_averaging"]["geocond"]
    assert node["n"] == row["n"] == len(frames)
    assert node["median"] == pytest.approx(row["median"], abs=1e-4)
    for key in ("within_5", "within_10", "localised"):
        assert node[key] == row[key], key


def test_live_equals_offline(live_run, offline_run):
    from geocond_core.evaluation.run_summary import summarize_run
    from geocond_ros.edges import edges_from_message
    from geocond_ros.offline import concat_edges, lost_flags_from_bag

    edges, *_ = live_run
    live = concat_edges([edges_from_message(m) for m in sorted(edges, key=lambda m: m.batch_id)])
    offline = offline_run
    for key in ("frame_ids", "decision", "refined"):
        np.testing.assert_array_equal(live[key], offline.edges[key], err_msg=key)
    for key in ("u", "g", "p_fail", "weight", "features", "T_ff", "T_refined"):
        np.testing.assert_array_equal(live[key], offline.edges[key], err_msg=key)
    assert summarize_run(live, offline.gt, lost_flags_from_bag(BAG)) == offline.summary
