"""The pose_graph node in full-pose mode (``mode:=full``) over real DDS: it publishes the fused
trajectory as nav_msgs/Path and a PoseArray, positions included."""

from __future__ import annotations

import numpy as np
import pytest
from fusion_edges import trajectory, window_edges

from geocond_core.geometry import camera_centers, quat_to_matrix, relative_poses, so3_exp
from geocond_core.geometry.alignment import ate_sim3


def _edge(i: int, j: int, T_ij: np.ndarray, u: float, weight: float, decision: int, p_fail: float = 0.01,
          covariance: np.ndarray | None = None):
    """An EdgeReliability ``i -> j`` with pose ``T_ij`` (feed-forward = refined) and ``covariance`` (1e-4 I)."""
    from geocond_ros.conversions import matrix_to_transform
    from msg_defs.msg import EdgeReliability

    x = EdgeReliability(frame_i=int(i), frame_j=int(j), uncertainty=u, weight=weight, gate=0.1,
                        failure_probability=p_fail, decision=decision, ff_j_from_i=matrix_to_transform(T_ij),
                        refined_j_from_i=matrix_to_transform(T_ij))
    x.features = [1.0] * 7
    x.covariance = (np.eye(6) * 1e-4 if covariance is None else np.asarray(covariance, np.float64)).ravel().tolist()
    return x


def _publish_tuples(probe, pub, frame_ids, T, tuple_id, decision: int, weights=None, covariances=None) -> None:
    """One EdgeReliabilityArray per tuple (batch id = tuple id) of the edges ``frame_ids (P, 2)``, ``T (P, 4, 4)``:
    u 0.1, weight 0.9 (or ``weights[e]``), ``decision``, covariance ``covariances[e]`` (default: :func:`_edge`'s)."""
    from msg_defs.msg import EdgeReliabilityArray

    for k in np.unique(tuple_id):
        edges = [_edge(frame_ids[e, 0], frame_ids[e, 1], T[e], 0.1, 0.9 if weights is None else float(weights[e]),
                       decision, covariance=None if covariances is None else covariances[e])
                 for e in np.flatnonzero(tuple_id == k)]
        pub.publish(EdgeReliabilityArray(batch_id=int(k), model_id="test", failure_threshold_deg=30.0, edges=edges))
        probe.spin_for(0.2)


def _edges_publisher(probe, proc, outputs):
    """Collect ``outputs`` ({topic: type}) and return a publisher of /geocond/edges the node subscribes to."""
    from geocond_ros.qos import latched_qos, output_qos
    from msg_defs.msg import EdgeReliabilityArray

    # the outputs are latched (transient local): a reader that matches the node's writer only after an
    # estimate was published still gets it (with volatile outputs CI once lost the join test's only estimate)
    subs = [probe.collect(topic, kind, latched_qos(10)) for topic, kind in outputs.items()]
    pub = probe.node.create_publisher(EdgeReliabilityArray, "/geocond/edges", output_qos(10))
    assert probe.spin_until(lambda: pub.get_subscription_count() >= 1, 120, proc), "pose_graph did not subscribe"
    assert probe.spin_until(lambda: all(s.get_publisher_count() >= 1 for s in subs), 120, proc), \
        "pose_graph's outputs were not matched"
    return pub


@pytest.mark.parametrize("robust", ["none", "gnc"])
def test_pose_graph_node_full_mode_publishes_path_and_positions(rclpy_context, robust):
    """A real pose_graph process in mode full: edges with translations and covariances in, a
    nav_msgs/Path and a PoseArray of the trajectory (up to a similarity) out; with
    ``fusion_robust:=gnc`` the rotation step is robust too (the estimate names its solver); a
    subscriber that joins after the solve gets the latched outputs."""
    from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped
    from nav_msgs.msg import Path as PathMsg

    from geocond_ros.qos import latched_qos
    from msg_defs.msg import EdgeReliability, PoseGraphEstimate
    from node_harness import Probe, start_node, stop

    T = trajectory(10)
    f, Tr, tid, _ = window_edges(T, np.random.default_rng(5), rot_noise=0.001, t_noise=0.002)
    ids = np.unique(f)  # the frames the windows cover, in id order (the Path's order)
    proc = start_node("pose_graph", "--mode", "full",
                      ros_args=("-p", "diagnostics_period:=0.2", "-p", f"fusion_robust:={robust}"))
    probe = Probe(rclpy_context)
    try:
        pub = _edges_publisher(probe, proc, {"/geocond/path": PathMsg, "/geocond/poses": PoseArray,
                                             "/geocond/pose_graph": PoseGraphEstimate,
                                             "/geocond/pose": PoseWithCovarianceStamped})
        _publish_tuples(probe, pub, f, Tr, tid, EdgeReliability.KEEP)

        def complete() -> bool:
            p = probe.got["/geocond/path"]
            return bool(p) and len(p[-1].poses) == len(ids)

        assert probe.spin_until(complete, 120, proc), f"no complete nav_msgs/Path; diagnostics {probe.last_diag('/pose_graph')}"
        path = probe.got["/geocond/path"][-1]
        c = np.array([[ps.pose.position.x, ps.pose.position.y, ps.pose.position.z] for ps in path.poses])
        assert ate_sim3(c, camera_centers(T)[ids]) < 0.05
        # the PoseArray and the estimate of the same solve come on topics of their own: they may arrive after the Path
        assert probe.spin_until(lambda: bool(probe.got["/geocond/poses"]) and
                                len(probe.got["/geocond/poses"][-1].poses) == len(ids), 10, proc)
        arr = probe.got["/geocond/poses"][-1]
        assert len(arr.poses) == len(ids) and any(p.position.x != 0.0 for p in arr.poses)
        assert probe.spin_until(lambda: bool(probe.got["/geocond/pose_graph"]) and
                                len(probe.got["/geocond/pose_graph"][-1].frame_ids) == len(ids), 10, proc)
        est = probe.got["/geocond/pose_graph"][-1]
        assert est.solver == ("full:gnc_tls" if robust == "gnc" else "full:chordal_lm")
        # every window's estimate of a pair that overlapping windows share is a measurement of its own
        assert len(f) > len({(int(a), int(b)) for a, b in f}) and est.edges_used + est.edges_pruned == len(f)
        # the newest frame with its marginal covariance (the Path's last pose; a covariance growing from frame 0)
        assert probe.spin_until(lambda: bool(probe.got["/geocond/pose"]) and
                                probe.got["/geocond/pose"][-1].pose.pose == path.poses[-1].pose, 10, proc)
        last = probe.got["/geocond/pose"][-1]
        assert last.pose.pose == path.poses[-1].pose and last.header.frame_id == path.header.frame_id
        C = np.array(last.pose.covariance).reshape(6, 6)
        assert np.isfinite(C).all() and np.allclose(C, C.T) and np.all(np.linalg.eigvalsh(C) > 0)
        want = f"frame {int(ids[-1])}"  # the node's diagnostics name the frame it published
        assert probe.spin_until(lambda: probe.last_diag("/pose_graph").get("pose") == want, 10, proc), \
            probe.last_diag("/pose_graph")
        # edges far tighter than their covariances say: a variance factor below 1, the marginals left as they are
        assert float(probe.last_diag("/pose_graph")["variance_factor"].split()[0]) < 1.0
        # latest-state topics are latched: a transient-local reader that joins after the solve still gets
        # the newest Path, pose and estimate (a volatile writer would not even match it)
        late = {topic: [] for topic in ("/geocond/path", "/geocond/pose", "/geocond/pose_graph")}
        for topic, kind in (("/geocond/path", PathMsg), ("/geocond/pose", PoseWithCovarianceStamped),
                            ("/geocond/pose_graph", PoseGraphEstimate)):
            probe.node.create_subscription(kind, topic, late[topic].append, latched_qos(1))
        assert probe.spin_until(lambda: all(late.values()), 10, proc), {t: len(m) for t, m in late.items()}
        assert late["/geocond/path"][-1].poses == probe.got["/geocond/path"][-1].poses
        assert late["/geocond/pose"][-1].pose == probe.got["/geocond/pose"][-1].pose
        assert late["/geocond/pose_graph"][-1].frame_ids == probe.got["/geocond/pose_graph"][-1].frame_ids
        assert proc.poll() is None, "pose_graph died"
    finally:
        probe.close()
        rc, out = stop(proc)
    assert rc == 0 and "Traceback" not in out, out


def test_pose_graph_node_scales_the_pose_covariance_of_edges_noisier_than_they_say(rclpy_context):
    """Edges whose errors are about 5 x the std their covariances give, through a real pose_graph process:
    the global test rejects them, the diagnostics name the variance factor, and the published covariance
    of the newest frame is the unscaled marginal times that factor (the core's ``fuse`` on the same edges
    with ``global_test=None``)."""
    from geometry_msgs.msg import PoseWithCovarianceStamped

    from geocond_core.control.fusion import fuse
    from msg_defs.msg import EdgeReliability
    from node_harness import Probe, start_node, stop

    T = trajectory(10)
    f, Tr, tid, _ = window_edges(T, np.random.default_rng(6), rot_noise=0.01, t_noise=0.02)
    cov = np.eye(6) * 0.002**2
    newest = int(f.max())
    proc = start_node("pose_graph", "--mode", "full", ros_args=("-p", "diagnostics_period:=0.2"))
    probe = Probe(rclpy_context)
    try:
        pub = _edges_publisher(probe, proc, {"/geocond/pose": PoseWithCovarianceStamped})
        _publish_tuples(probe, pub, f, Tr, tid, EdgeReliability.KEEP, covariances=np.broadcast_to(cov, (len(f), 6, 6)))

        def scaled() -> bool:
            return "marginals scaled by the variance factor" in str(probe.last_diag("/pose_graph").get("pose", ""))

        assert probe.spin_until(scaled, 120, proc), probe.last_diag("/pose_graph")
        assert probe.spin_until(lambda: bool(probe.got["/geocond/pose"]), 10, proc)
        C = np.array(probe.got["/geocond/pose"][-1].pose.covariance).reshape(6, 6)
        args = (f, Tr, tid, np.full(len(f), 0.9), np.broadcast_to(cov, (len(f), 6, 6)))
        core = fuse(*args, mode="full", covariance_of=[newest])
        plain = fuse(*args, mode="full", covariance_of=[newest], global_test=None)
        assert core.covariance_scale > 5.0 and core.covariance_scale == core.variance_factor
        np.testing.assert_allclose(C, core.pose_covariance[newest], rtol=1e-3, atol=1e-12)
        np.testing.assert_allclose(C, plain.pose_covariance[newest] * core.covariance_scale, rtol=1e-3, atol=1e-12)
        assert f"{core.covariance_scale:.3g}" in probe.last_diag("/pose_graph")["pose"]
        assert proc.poll() is None, "pose_graph died"
    finally:
        probe.close()
        rc, out = stop(proc)
    assert rc == 0 and "Traceback" not in out, out


def test_pose_graph_node_publishes_the_pose_of_a_piece_whose_scale_is_free(rclpy_context):
    """The edges of ``tests/core/control/test_fusion.py``'s stream whose two pieces share one frame (their
    relative scale unobservable) through a real pose_graph process, one array per tuple: the newest
    frame's pose and covariance are published, and the diagnostics say the marginals took the weak
    scale prior (before, gtsam found them indeterminate and ``/geocond/pose`` stayed silent)."""
    from pathlib import Path

    from geometry_msgs.msg import PoseWithCovarianceStamped

    from msg_defs.msg import EdgeReliability
    from node_harness import Probe, start_node, stop

    z = np.load(Path(__file__).parents[1] / "core" / "control" / "data" / "outdoor_9_refined_edges.npz")
    proc = start_node("pose_graph", "--mode", "full",
                      ros_args=("-p", "diagnostics_period:=0.2", "-p", "fusion_robust:=gnc"))
    probe = Probe(rclpy_context)
    try:
        pub = _edges_publisher(probe, proc, {"/geocond/pose": PoseWithCovarianceStamped})
        _publish_tuples(probe, pub, z["frame_ids"], z["T"], z["tuple_id"], EdgeReliability.REFINE, z["weights"],
                        z["covariance"])
        newest = int(z["frame_ids"].max())

        def prior_named() -> bool:
            return str(probe.last_diag("/pose_graph").get("pose", "")).startswith(f"frame {newest} (a fused piece's scale")

        assert probe.spin_until(prior_named, 120, proc), probe.last_diag("/pose_graph")
        assert probe.spin_until(lambda: bool(probe.got["/geocond/pose"]), 10, proc)
        C = np.array(probe.got["/geocond/pose"][-1].pose.covariance).reshape(6, 6)
        assert np.isfinite(C).all() and np.allclose(C, C.T) and np.all(np.linalg.eigvalsh(C) > 0)
        assert proc.poll() is None, "pose_graph died"
    finally:
        probe.close()
        rc, out = stop(proc)
    assert rc == 0 and "Traceback" not in out, out


def test_pose_graph_node_full_mode_restores_every_batchs_estimate_from_its_journal(rclpy_context, tmp_path):
    """mode full with a journal: every batch's estimate of a pair that overlapping windows share is a
    journal line of its own, and a restarted node restores all of them: its next estimate (on an
    array that adds nothing) fuses the same measurements to the same poses."""
    from msg_defs.msg import EdgeReliability, EdgeReliabilityArray, PoseGraphEstimate
    from node_harness import Probe, start_node, stop

    T = trajectory(10)
    f, Tr, tid, _ = window_edges(T, np.random.default_rng(5), rot_noise=0.001, t_noise=0.002)
    journal = tmp_path / "pg.jsonl"
    args = ("--mode", "full", "--journal", str(journal))
    ros_args = ("-p", "diagnostics_period:=0.2")
    proc = start_node("pose_graph", *args, ros_args=ros_args)
    probe = Probe(rclpy_context)
    try:
        pub = _edges_publisher(probe, proc, {"/geocond/pose_graph": PoseGraphEstimate})
        est = probe.got["/geocond/pose_graph"]
        _publish_tuples(probe, pub, f, Tr, tid, EdgeReliability.KEEP)
        assert probe.spin_until(lambda: bool(est) and est[-1].edges_used + est[-1].edges_pruned == len(f), 120, proc), \
            probe.last_diag("/pose_graph")
        before = est[-1]
        assert len(journal.read_text().splitlines()) == len(f) > len({(int(a), int(b)) for a, b in f})
        rc, out = stop(proc)
        assert rc == 0, out
        proc = start_node("pose_graph", *args, ros_args=ros_args)
        n_before = len(est)
        assert probe.spin_until(lambda: pub.get_subscription_count() >= 1, 120, proc)
        assert probe.spin_until(lambda: probe.last_diag("/pose_graph").get("restored_edges") == str(len(f)), 60, proc), \
            probe.last_diag("/pose_graph")
        pruned = _edge(0, 9, np.eye(4), 3.0, 0.0, EdgeReliability.PRUNE, 0.9)
        pub.publish(EdgeReliabilityArray(batch_id=99, model_id="test", failure_threshold_deg=30.0, edges=[pruned]))
        assert probe.spin_until(lambda: len(est) > n_before, 60, proc), probe.last_diag("/pose_graph")
        after = est[-1]
        assert after.edges_used + after.edges_pruned == len(f) and list(after.frame_ids) == list(before.frame_ids)
        qa, qb = (np.array([[o.x, o.y, o.z, o.w] for o in m.world_from_camera]) for m in (after, before))
        assert np.allclose(np.abs(np.sum(qa * qb, axis=1)), 1.0, atol=1e-6)
    finally:
        probe.close()
        rc, out = stop(proc)
    assert rc == 0 and "Traceback" not in out, out


@pytest.mark.parametrize("join", [False, True])
def test_pose_graph_node_joins_components_with_pruned_edges(rclpy_context, join, tmp_path):
    """A real pose_graph process: frames 0-3 joined by KEEP edges, frame 4 reached only by PRUNE
    edges (one good, one 40 deg off with a higher u). Without ``join_components`` frame 4 is not
    estimated; with it, it is placed through the lowest-u pruned edge and the other frames keep
    their rotations; the join candidates go to the journal and a restarted node restores them."""
    from geometry_msgs.msg import PoseArray

    from msg_defs.msg import EdgeReliability, EdgeReliabilityArray, PoseGraphEstimate
    from node_harness import Probe, start_node, stop

    rng = np.random.default_rng(2)
    Rw = [so3_exp(rng.normal(size=3) * 0.3) for _ in range(5)]  # camera-from-world rotations
    T = np.tile(np.eye(4), (5, 1, 1))
    T[:, :3, :3] = np.stack(Rw)
    spec = [(0, 1, 0.1, EdgeReliability.KEEP), (1, 2, 0.1, EdgeReliability.KEEP), (2, 3, 0.1, EdgeReliability.KEEP),
            (0, 2, 0.1, EdgeReliability.KEEP), (3, 4, 2.0, EdgeReliability.PRUNE), (2, 4, 3.0, EdgeReliability.PRUNE)]
    journal = tmp_path / "pg.jsonl"
    ros_args = ("-p", f"join_components:={'true' if join else 'false'}", "-p", "diagnostics_period:=0.2")
    proc = start_node("pose_graph", "--journal", str(journal), ros_args=ros_args)
    probe = Probe(rclpy_context)
    try:
        pub = _edges_publisher(probe, proc, {"/geocond/pose_graph": PoseGraphEstimate, "/geocond/poses": PoseArray})
        edges = []
        for i, j, u, decision in spec:
            rel = relative_poses(T, np.array([[i, j]]))[0]
            if (i, j) == (2, 4):
                rel[:3, :3] = so3_exp(np.array([0.0, 0.7, 0.0])) @ rel[:3, :3]  # a 40 deg failure
            pruned = decision == EdgeReliability.PRUNE
            edges.append(_edge(i, j, rel, u, 0.0 if pruned else float(np.exp(-u)), decision, 0.9 if u > 1 else 0.01))
        pub.publish(EdgeReliabilityArray(batch_id=1, model_id="test", failure_threshold_deg=30.0, edges=edges))
        assert probe.spin_until(lambda: bool(probe.got["/geocond/pose_graph"]), 60, proc), \
            f"no estimate; diagnostics {probe.last_diag('/pose_graph')}"
        est = probe.got["/geocond/pose_graph"][-1]
        ids = list(est.frame_ids)
        assert ids == ([0, 1, 2, 3, 4] if join else [0, 1, 2, 3])
        assert est.edges_used == (5 if join else 4)
        q = np.array([[o.x, o.y, o.z, o.w] for o in est.world_from_camera])
        R_wc = quat_to_matrix(q)  # world-from-camera; align the gauge on frame 0
        align = R_wc[0] @ Rw[0]
        for k, n in enumerate(ids):
            err = np.degrees(np.arccos(np.clip((np.trace((align @ Rw[n].T).T @ R_wc[k]) - 1) / 2, -1, 1)))
            assert err < 1e-3, (n, err)  # exact edges: every frame, frame 4 through the good pruned edge
        assert proc.poll() is None, "pose_graph died"
        lines = journal.read_text().splitlines()
        assert len(lines) == (6 if join else 4) and sum('"candidate": true' in ln for ln in lines) == (2 if join else 0)
        if join:  # a restart restores the candidates: the next estimate places frame 4 again
            rc, out = stop(proc)
            assert rc == 0, out
            proc = start_node("pose_graph", "--journal", str(journal), ros_args=ros_args)
            n_before = len(probe.got["/geocond/pose_graph"])
            assert probe.spin_until(lambda: pub.get_subscription_count() >= 1, 120, proc)
            assert probe.spin_until(lambda: probe.last_diag("/pose_graph").get("restored_edges") == "6", 60, proc)
            pub.publish(EdgeReliabilityArray(batch_id=2, model_id="test", failure_threshold_deg=30.0, edges=edges[:1]))
            assert probe.spin_until(lambda: len(probe.got["/geocond/pose_graph"]) > n_before, 60, proc)
            assert list(probe.got["/geocond/pose_graph"][-1].frame_ids) == [0, 1, 2, 3, 4]
    finally:
        probe.close()
        rc, out = stop(proc)
    assert rc == 0 and "Traceback" not in out, out
