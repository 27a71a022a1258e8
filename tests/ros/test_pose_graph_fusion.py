"""The pose_graph node in full-pose mode (``mode:=full``) over real DDS: it publishes the fused
trajectory as nav_msgs/Path and a PoseArray, positions included."""

from __future__ import annotations

import numpy as np
import pytest
from fusion_edges import trajectory, window_edges

from geocond_core.geometry import camera_centers, look_at, relative_poses, so3_exp
from geocond_core.geometry.alignment import ate_sim3


def test_pose_graph_node_full_mode_publishes_path_and_positions(rclpy_context):
    """A real pose_graph process in mode full: edges with translations and covariances in, a
    nav_msgs/Path and a PoseArray of the trajectory (up to a similarity) out."""
    from geometry_msgs.msg import PoseArray
    from nav_msgs.msg import Path as PathMsg

    from geocond_ros.conversions import matrix_to_transform
    from geocond_ros.qos import output_qos
    from msg_defs.msg import EdgeReliability, EdgeReliabilityArray
    from node_harness import Probe, start_node, stop

    T = trajectory(10)
    f, Tr, tid, _ = window_edges(T, np.random.default_rng(5), rot_noise=0.001, t_noise=0.002)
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
