"""Peer process for tests/ros/test_dds_loopback.py: publishes N EdgeReliabilityArray messages.

usage: python tests/pubsub_peer.py N   (ROS_DOMAIN_ID comes from the environment)
Waits for a subscriber, publishes, waits until every message is acknowledged, exits 0.
"""

from __future__ import annotations

import sys
import time

import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy

from msg_defs.msg import EdgeReliability, EdgeReliabilityArray


def make_array(k: int) -> EdgeReliabilityArray:
    """Deterministic message number k (the subscriber rebuilds it to compare)."""
    msg = EdgeReliabilityArray(batch_id=k, model_id="test-model", failure_threshold_deg=30.0)
    msg.header.frame_id = "world"
    msg.feature_names = ["parallax", "covisibility"]
    for e in range(4):
        edge = EdgeReliability(frame_i=k, frame_j=k + e + 1, uncertainty=0.1 * e, gate=0.5,
                               decision=e % 4, refined=bool(e % 2))
        edge.ff_j_from_i.translation.x = float(k)
        edge.ff_j_from_i.rotation.w = 1.0
        edge.covariance[0] = 1.0 + e
        edge.features = [float(e), 2.0 * e]
        msg.edges.append(edge)
    return msg


def main() -> int:
    n = int(sys.argv[1])
    rclpy.init()
    node = rclpy.create_node("edge_publisher_peer")
    pub = node.create_publisher(EdgeReliabilityArray, "/geocond/edges",
                                QoSProfile(depth=n, reliability=ReliabilityPolicy.RELIABLE))
    deadline = time.monotonic() + 20.0
    while pub.get_subscription_count() == 0:
        if time.monotonic() > deadline:
            print("no subscriber matched within 20 s", file=sys.stderr)
            return 2
        time.sleep(0.05)
    for k in range(n):
        pub.publish(make_array(k))
    ok = pub.wait_for_all_acked(rclpy.duration.Duration(seconds=10))
    node.destroy_node()
    rclpy.shutdown()
    return 0 if ok else 3


if __name__ == "__main__":
    sys.exit(main())
