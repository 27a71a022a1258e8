"""Soak: the bundled bag looped through the full supervised graph for 10 minutes (issue 9).

``geocond launch --bag bags/demo --loop --rate R --record OUT`` (predictor with
``config/geocond.yaml``, gated bundle adjustment; pose_graph with its journal; recorder; the
player looping the bag) runs for ``--seconds`` (600). ``--rate`` (0.25: one batch every 2 s, about
half the predictor's capacity) keeps the load sustainable, so every message must get through.
A probe on its own DDS participant counts the edge arrays and reads every node's
``/diagnostics``; the benchmark samples each node's RSS. Then SIGTERM to the supervisor.

Figures: crashes (node restarts seen by the supervisor, nodes whose pid changed), RSS per node at
the start (after ``--warmup``) and at the end, and lost messages: batches the player published
(its final count) vs edge arrays the probe received and arrays in the recorded bag; the nodes'
last ``/diagnostics`` counts (rejected / dropped must stay 0).
Prints one JSON object.

    python benchmarks/bench_soak.py [--seconds 600] [--rate 0.25]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from procstat import rss_kib

ROOT = Path(__file__).resolve().parents[1]
BAG = ROOT / "bags" / "demo"
NODES = ("predictor", "pose_graph", "recorder", "bag_player")


def _node_pids() -> dict[str, int]:
    """pid of each ``python -m geocond_ros.nodes.<name>`` process on this machine."""
    out = {}
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            argv = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        for name in NODES:
            if f"geocond_ros.nodes.{name}".encode() in argv:
                out[name] = int(proc.name)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--rate", type=float, default=0.25, help="bag replay rate (the bag has 2 batches/s at 1.0)")
    ap.add_argument("--warmup", type=float, default=60.0, help="seconds before the start RSS sample")
    args = ap.parse_args(argv)
    os.environ.setdefault("ROS_DOMAIN_ID", "93")

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    from geocond_ros.bag import BagReader
    from geocond_ros.qos import output_qos
    from msg_defs.msg import EdgeReliabilityArray

    work = Path(tempfile.mkdtemp(prefix="geocond_soak_"))
    rec = work / "rec"
    sup = subprocess.Popen([sys.executable, "-m", "geocond_ros.supervisor", "--bag", str(BAG), "--loop",
                            "--rate", str(args.rate), "--record", str(rec), "--log-dir", str(work / "logs"),
                            "--status-period", "0"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                           text=True, start_new_session=True)
    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("soak_probe", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    arrays: list[int] = []
    diag: dict[str, dict[str, str]] = {}
    node.create_subscription(EdgeReliabilityArray, "/geocond/edges", lambda m: arrays.append(int(m.batch_id)),
                             output_qos(50))

    def on_diag(msg) -> None:
        for st in msg.status:
            diag[st.name.strip("/").split("/")[-1].split(":")[0]] = {kv.key: kv.value for kv in st.values}

    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, output_qos(50))
    t0 = time.monotonic()
    samples: dict[str, list[tuple[float, float]]] = {n: [] for n in NODES}
    pids0: dict[str, int] = {}
    next_sample = 0.0
    try:
        while time.monotonic() - t0 < args.seconds:
            ex.spin_once(timeout_sec=0.05)
            now = time.monotonic() - t0
            if now >= next_sample:
                next_sample = now + 5.0
                pids = _node_pids()
                if not pids0 and now >= args.warmup:
                    pids0 = dict(pids)
                for name, pid in pids.items():
                    try:
                        samples[name].append((now, round(rss_kib(pid)[0] / 1024, 1)))
                    except (OSError, KeyError):  # exited between listing and reading (zombie: no VmRSS)
                        pass
            if sup.poll() is not None:
                break
        pids_end = _node_pids()
        alive = sup.poll() is None
        if alive:
            sup.send_signal(signal.SIGTERM)  # the supervisor stops the player, drains the others, then the recorder
        end = time.monotonic() + 120
        while sup.poll() is None and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)  # arrays of the batches in flight still count
        out, _ = sup.communicate(timeout=30)
    finally:
        if sup.poll() is None:
            sup.kill()
        ex.shutdown()
        node.destroy_node()
        ctx.try_shutdown()
    recorded = sum(1 for m in BagReader(rec).messages(["/geocond/edges"]))
    restarts = len(re.findall(r"started \w+ \(pid \d+, restart \d+\)", out))
    exits = re.findall(r"(\w+) exited \(([^)]*)\)", out)

    def rss(name: str) -> dict[str, float]:
        s = [v for t, v in samples[name] if t >= args.warmup]
        return {"start_mib": s[0], "end_mib": s[-1], "max_mib": max(s)} if s else {}

    def counts(name: str) -> dict[str, int]:
        return {k: int(diag.get(name, {}).get(k, -1)) for k in ("received", "published", "rejected", "dropped")}

    pred, graph = counts("predictor"), counts("pose_graph")
    m = re.search(r"published (\d+) messages", (work / "logs" / "bag_player.log").read_text())
    published = int(m.group(1)) if m else -1
    # per batch: image batch, backbone output, ground truth; a pass cut after the output still counts
    batches_played = published // 3 + (published % 3 == 2)
    result = {
        "benchmark": "soak", "seconds": round(time.monotonic() - t0, 1), "rate": args.rate,
        "graph": "geocond launch --bag bags/demo --loop (predictor gated BA, pose_graph + journal, recorder)",
        "supervisor_alive_until_stopped": alive, "supervisor_exit": sup.returncode,
        "node_restarts": restarts, "unexpected_exits": exits,
        "pids_changed": sorted(n for n in pids0 if pids_end.get(n) != pids0[n]),
        "messages_played": published, "batches_played": batches_played,
        "edge_arrays_received_by_probe": len(arrays),
        "edge_arrays_recorded": recorded,
        "lost_valid_messages": batches_played - len(arrays),
        "diagnostics_at_stop": {"predictor": pred, "pose_graph": graph},
        "rss": {n: rss(n) for n in ("predictor", "pose_graph", "recorder", "bag_player")},
        "work_dir": str(work),
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
