"""geocond_core.control.fusion (global-SfM route + Pose3 graph with per-tuple scales, Umeyama ATE) and the
pose_graph node's full mode over real DDS (nav_msgs/Path and PoseArray with positions)."""

from __future__ import annotations

import numpy as np
import pytest

from geocond_core.control.fusion import fixed_sigma_covariance, fuse, world_directions
from geocond_core.geometry.alignment import ate_sim3, umeyama_sim3
from geocond_core.experiments.fusion import relative_length_std
from geocond_core.geometry import camera_centers, look_at, relative_poses, so3_exp


def _trajectory(n: int = 14) -> np.ndarray:
    ang = np.linspace(0, 1.4 * np.pi, n)
    eyes = np.column_stack([4 * np.cos(ang), 0.3 * np.sin(3 * ang), 4 * np.sin(ang)])
    return np.array([look_at(e, np.zeros(3)) for e in eyes])


def _edges(T: np.ndarray, rng, rot_noise: float = 0.0, t_noise: float = 0.0, window: int = 5, stride: int = 2):
    """Edges of overlapping windows, each window's translations in its own random scale."""
    fids, Ts, tids, scales = [], [], [], []
    pairs = np.array([(a, b) for a in range(window) for b in range(a + 1, window)])
    for k, s0 in enumerate(range(0, len(T) - window + 1, stride)):
        w = np.arange(s0, s0 + window)
        Tr = relative_poses(T[w], pairs)
        s = rng.uniform(0.3, 3.0)
        for m in range(len(Tr)):
            Tr[m, :3, :3] = Tr[m, :3, :3] @ so3_exp(rng.normal(0, rot_noise, 3) + 1e-300)
            Tr[m, :3, 3] = (Tr[m, :3, 3] + rng.normal(0, t_noise, 3)) * s
        fids.append(w[pairs]), Ts.append(Tr), tids.append(np.full(len(Tr), k)), scales.append(s)
    return np.concatenate(fids), np.concatenate(Ts), np.concatenate(tids), np.array(scales)


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(20, 3))
    R = so3_exp(np.array([0.3, -0.2, 0.5]))
    Y = 2.5 * X @ R.T + np.array([1.0, -2.0, 0.5])
    s, R_est, t = umeyama_sim3(X, Y)
    assert s == pytest.approx(2.5) and np.allclose(R_est, R) and np.allclose(t, [1.0, -2.0, 0.5])
    assert ate_sim3(X, Y) < 1e-12
    assert ate_sim3(X, Y + rng.normal(scale=0.1, size=Y.shape)) > 0.05
    with pytest.raises(ValueError):
        umeyama_sim3(X[:2], Y[:2])


def test_world_directions_point_from_j_to_i():
    T = _trajectory(4)
    pairs = np.array([[0, 1], [1, 3]])
    Tr = relative_poses(T, pairs)
    R_wj = np.swapaxes(T[pairs[:, 1], :3, :3], 1, 2)
    c = camera_centers(T)
    d = world_directions(Tr, R_wj)
    ref = c[pairs[:, 0]] - c[pairs[:, 1]]
    np.testing.assert_allclose(d, ref / np.linalg.norm(ref, axis=1, keepdims=True), atol=1e-12)


@pytest.mark.parametrize("mode", ["sfm", "full"])
def test_noise_free_edges_with_per_tuple_scales_give_the_trajectory(mode):
    T = _trajectory()
    f, Tr, tid, scales = _edges(T, np.random.default_rng(1))
    r = fuse(f, Tr, tid, None, fixed_sigma_covariance(len(f)), mode=mode)
    assert r.fused.all()
    assert ate_sim3(r.centres, camera_centers(T)[r.node_ids]) < 1e-6
    if mode == "full":  # recovered tuple scales are the generating ones up to the global gauge
        est = np.array([r.scales[k] for k in sorted(r.scales)])
        ratio = est * scales
        np.testing.assert_allclose(ratio / ratio[0], 1.0, rtol=1e-5)


def test_covariances_downweight_noisy_edges_and_mfas_drops_a_flipped_direction():
    rng = np.random.default_rng(2)
    T = _trajectory()
    f, Tr, tid, _ = _edges(T, rng, rot_noise=0.002, t_noise=0.005)
    noisy = rng.random(len(f)) < 0.3
    for k in np.flatnonzero(noisy):  # 30 % of the edges get a 10x larger direction error
        n = np.linalg.norm(Tr[k, :3, 3])
        Tr[k, :3, 3] += rng.normal(0, 0.1, 3) * n
    cov = fixed_sigma_covariance(len(f), 0.01)
    tn2 = np.sum(Tr[:, :3, 3] ** 2, 1)
    cov[:, :3, :3] *= np.where(noisy, 100.0, 1.0)[:, None, None] * tn2[:, None, None]
    gt = camera_centers(T)
    fixed = fuse(f, Tr, tid, None, fixed_sigma_covariance(len(f), 0.01), mode="full")
    ours = fuse(f, Tr, tid, None, cov, mode="full")
    assert ate_sim3(ours.centres, gt[ours.node_ids]) < 0.7 * ate_sim3(fixed.centres, gt[fixed.node_ids])
    # sign-flipped translations (a classic two-view failure): MFAS drops the one across 4 frames;
    # the one between neighbours passes MFAS's ordering test, and GNC rejects it in the Pose3 graph
    f2, T2, tid2, _ = _edges(T, np.random.default_rng(3), rot_noise=0.001, t_noise=0.002)
    assert tuple(f2[3]) == (0, 4) and tuple(f2[7]) == (2, 3)
    T2[[3, 7], :3, 3] *= -1
    r = fuse(f2, T2, tid2, None, fixed_sigma_covariance(len(f2)), mode="full", robust="gnc")
    assert not r.direction_inlier[3] and r.direction_inlier.mean() > 0.8
    assert r.gnc_weight[7] < 0.5 and np.median(r.gnc_weight[r.direction_inlier]) > 0.5
    assert ate_sim3(r.centres, gt[r.node_ids]) < 0.1


def test_relative_length_std_and_bad_input():
    T = _trajectory()
    f, Tr, tid, _ = _edges(T, np.random.default_rng(4))
    e = {"T": Tr, "tuple_id": tid, "frame_ids": f, "decision": np.zeros(len(f), np.uint8), "gt_cam_from_world": T}
    assert relative_length_std([e]) <= 1e-3  # exact lengths up to each tuple's scale
    with pytest.raises(ValueError, match="frame_ids"):
        fuse(f[:, :1], Tr, tid)
    with pytest.raises(ValueError, match="itself"):
        fuse(np.array([[1, 1]]), Tr[:1], tid[:1])
    with pytest.raises(ValueError, match="mode"):
        fuse(f, Tr, tid, mode="bogus")


def test_pose_graph_node_full_mode_publishes_path_and_positions(rclpy_context):
    """A real pose_graph process in mode full: edges with translations and covariances in, a
    nav_msgs/Path and a PoseArray of the trajectory (up to a similarity) out."""
    from geometry_msgs.msg import PoseArray
    from nav_msgs.msg import Path as PathMsg

    from geocond_ros.conversions import matrix_to_transform
    from geocond_ros.qos import output_qos
    from msg_defs.msg import EdgeReliability, EdgeReliabilityArray
    from node_harness import Probe, start_node, stop

    T = _trajectory(10)
    f, Tr, tid, _ = _edges(T, np.random.default_rng(5), rot_noise=0.001, t_noise=0.002)
    ids = np.unique(f)  # the frames the windows cover, in id order (the Path's order)
    proc = start_node("pose_graph", "--mode", "full", ros_args=("-p", "diagnostics_period:=0.2"))
    probe = Probe(rclpy_context)
    try:
        probe.collect("/geocond/path", PathMsg, output_qos(10))
        probe.collect("/geocond/poses", PoseArray, output_qos(10))
        pub = probe.node.create_publisher(EdgeReliabilityArray, "/geocond/edges", output_qos(10))
        assert probe.spin_until(lambda: pub.get_subscription_count() >= 1, 120, proc), "pose_graph did not subscribe"
        for k in np.unique(tid):  # one array per tuple (batch id = tuple)
            m = np.flatnonzero(tid == k)
            edges = []
            for e in m:
                x = EdgeReliability(frame_i=int(f[e, 0]), frame_j=int(f[e, 1]), uncertainty=0.1, weight=0.9, gate=0.1,
                                    failure_probability=0.01, decision=EdgeReliability.KEEP,
                                    ff_j_from_i=matrix_to_transform(Tr[e]), refined_j_from_i=matrix_to_transform(Tr[e]))
                x.features = [1.0] * 7
                x.covariance = (np.eye(6) * 1e-4).ravel().tolist()
                edges.append(x)
            pub.publish(EdgeReliabilityArray(batch_id=int(k), model_id="test", failure_threshold_deg=30.0, edges=edges))
            probe.spin_for(0.2)

        def complete() -> bool:
            p = probe.got["/geocond/path"]
            return bool(p) and len(p[-1].poses) == len(ids)

        assert probe.spin_until(complete, 120, proc), f"no complete nav_msgs/Path; diagnostics {probe.last_diag('/pose_graph')}"
        path = probe.got["/geocond/path"][-1]
        c = np.array([[ps.pose.position.x, ps.pose.position.y, ps.pose.position.z] for ps in path.poses])
        assert ate_sim3(c, camera_centers(T)[ids]) < 0.05
        arr = probe.got["/geocond/poses"][-1]
        assert len(arr.poses) == len(ids) and any(p.position.x != 0.0 for p in arr.poses)
        assert proc.poll() is None, "pose_graph died"
    finally:
        probe.close()
        rc, out = stop(proc)
    assert rc == 0 and "Traceback" not in out, out
