"""Two rclpy nodes in two processes exchange EdgeReliabilityArray over DDS on loopback."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message

from msg_defs.msg import EdgeReliabilityArray

from pubsub_peer import make_array

N = 20


def test_edge_array_crosses_processes(rclpy_context):
    node = rclpy.create_node("edge_subscriber", context=rclpy_context)
    received: list[EdgeReliabilityArray] = []
    node.create_subscription(EdgeReliabilityArray, "/geocond/edges", received.append,
                             QoSProfile(depth=N, reliability=ReliabilityPolicy.RELIABLE))
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    peer = subprocess.Popen([sys.executable, str(Path(__file__).parents[1] / "pubsub_peer.py"), str(N)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 40.0
    try:
        while len(received) < N and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
        rc = peer.wait(timeout=30)
    finally:
        if peer.poll() is None:
            peer.kill()
        executor.shutdown()
        node.destroy_node()
    assert rc == 0, peer.stdout.read()
    assert [m.batch_id for m in received] == list(range(N))
    # float32 fields arrive rounded: compare against the sender's message as CDR carries it
    expected = [deserialize_message(serialize_message(make_array(k)), EdgeReliabilityArray) for k in range(N)]
    assert received == expected
    assert received[3].edges[2].frame_j == 6 and received[3].edges[2].ff_j_from_i.translation.x == 3.0
