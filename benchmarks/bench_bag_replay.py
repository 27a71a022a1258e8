"""Bag replay throughput: the bundled bag read and published at rate 0 to a live subscriber.

Reports the reader alone (MB/s of decompressed payload parsed by ``geocond_ros.bag.BagReader``)
and the full replay through DDS on loopback (``bag_player`` process, rate 0, waiting for
acknowledgements) to a subscriber in this process that counts every message. One JSON object.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BAG = ROOT / "bags" / "demo"


def main() -> None:
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from geocond_ros.bag import BagReader
    from msg_defs.msg import BackboneOutput, FramePoses, ImageBatch

    t0 = time.perf_counter()
    msgs = list(BagReader(BAG).messages())
    t_read = time.perf_counter() - t0
    payload = sum(len(m.data) for m in msgs)
    os.environ.setdefault("ROS_DOMAIN_ID", "93")
    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("bench_replay_sink", context=ctx)
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    got = {"n": 0, "bytes": 0, "last": 0.0}

    def sink(data: bytes) -> None:
        got["n"] += 1
        got["bytes"] += len(data)
        got["last"] = time.perf_counter()

    for topic, cls in (("/geocond/image_batch", ImageBatch), ("/geocond/backbone_output", BackboneOutput),
                       ("/geocond/ground_truth", FramePoses)):
        node.create_subscription(cls, topic, sink, qos, raw=True)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    player = subprocess.Popen([sys.executable, "-m", "geocond_ros.nodes.bag_player", "--bag", str(BAG), "--rate", "0",
                               "--wait-for-subscribers", "1"], cwd=ROOT, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True)
    try:
        first = None
        deadline = time.monotonic() + 120
        while got["n"] < len(msgs) and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.01)
            if first is None and got["n"]:
                first = time.perf_counter()
        rc = player.wait(timeout=60)
    finally:
        if player.poll() is None:
            player.kill()
        ex.shutdown()
        node.destroy_node()
        ctx.try_shutdown()
    span = (got["last"] - first) if first else float("nan")
    print(json.dumps({"benchmark": "bag_replay", "bag": "bags/demo", "messages": len(msgs),
                      "payload_mb": round(payload / 1e6, 2),
                      "reader_mb_per_s": round(payload / 1e6 / t_read, 1),
                      "received": got["n"], "player_exit": rc,
                      "replay_mb_per_s": round(got["bytes"] / 1e6 / span, 1) if first else None,
                      "replay_seconds_first_to_last": round(span, 3)}))


if __name__ == "__main__":
    main()
