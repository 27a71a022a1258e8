"""Overload: the predictor and the pose graph fed at 3x their measured capacity (issue 9).

Real node processes over DDS on loopback, with ``config/geocond.yaml`` (the predictor gated
bundle adjustment on, queue_size 32). For each node:

1. **capacity**: predictor -- a burst of 8 batches (within the QoS depth, so none is dropped),
   capacity = answers per second while it works through them; pose graph -- arrays sent one at
   a time (each waits for its estimate) once its sliding window (``window`` 200 frames) is full,
   capacity = 1 / median time per array;
2. **overload**: ``--factor`` (3) x capacity for ``--seconds`` (60) s: peak RSS of the node
   (``VmHWM``), what was answered, what the node counted as dropped (the predictor drops the
   oldest waiting batch; the pose graph drops nothing and coalesces arrays into one estimate),
   whether anything went missing uncounted, latency of what was processed (p50 / p99 / max);
3. **recovery**: 0.5 x capacity for ``--recovery`` (20) s: no new drops, every message answered.

Inputs: the predictor gets the bundled bag's 12 (ImageBatch, BackboneOutput) pairs, cycled with
fresh batch ids (patched into the raw CDR); the pose graph a synthetic stream of 5-frame
tuples (3 new frames each, 10 edges with 1 degree rotation noise). Prints one JSON object.

    python benchmarks/bench_overload.py [--seconds 60] [--factor 3] [--recovery 20]
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from driver import Driver
from procstat import rss_kib

ROOT = Path(__file__).resolve().parents[1]
BAG = ROOT / "bags" / "demo"
CONFIG = ROOT / "config" / "geocond.yaml"


def _pct(x: list[float]) -> dict[str, float]:
    a = np.asarray(x) * 1e3
    if a.size == 0:
        return {"n": 0}
    return {"n": int(a.size), "p50_ms": round(float(np.median(a)), 1), "p99_ms": round(float(np.percentile(a, 99)), 1),
            "max_ms": round(float(a.max()), 1)}


def _start(name: str, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", f"geocond_ros.nodes.{name}", "--ros-args", "--params-file",
                             str(CONFIG), "-p", "diagnostics_period:=0.5", *extra], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _batch_id_offset(raw: bytes, cls: type) -> int:
    """Byte offset of the uint64 ``batch_id`` in a message's CDR (found by changing it)."""
    from rclpy.serialization import deserialize_message, serialize_message

    msg = deserialize_message(raw, cls)
    msg.batch_id = 0x0123456789ABCDEF
    off = serialize_message(msg).find(struct.pack("<Q", 0x0123456789ABCDEF))
    assert off > 0
    return off


# --------------------------------------------------------------------------- predictor
def bench_predictor(args) -> dict:
    from rclpy.serialization import deserialize_message

    from geocond_ros.bag import BagReader
    from geocond_ros.qos import output_qos
    from msg_defs.msg import BackboneOutput, EdgeReliabilityArray, ImageBatch

    pairs: dict[int, dict[str, bytes]] = {}
    kinds = {"/geocond/image_batch": ImageBatch, "/geocond/backbone_output": BackboneOutput}
    for m in BagReader(BAG).messages(list(kinds)):
        bid = int(deserialize_message(bytes(m.data), kinds[m.topic]).batch_id)
        pairs.setdefault(bid, {})[m.topic] = bytes(m.data)
    pool = [p for _, p in sorted(pairs.items()) if len(p) == 2]
    offsets = [{t: _batch_id_offset(p[t], cls) for t, cls in kinds.items()} for p in pool]

    proc = _start("predictor")
    d = Driver("predictor", "bench_overload")
    try:
        qos = output_qos(10)
        pubs = {t: d.node.create_publisher(cls, t, qos) for t, cls in kinds.items()}
        answered: dict[int, float] = {}
        order: list[int] = []

        def on_edges(msg) -> None:
            answered.setdefault(int(msg.batch_id), time.perf_counter())
            order.append(int(msg.batch_id))

        d.node.create_subscription(EdgeReliabilityArray, "/geocond/edges", on_edges, qos)
        assert d.spin_until(lambda: all(p.get_subscription_count() >= 1 for p in pubs.values())
                            and d.node.count_publishers("/geocond/edges") >= 1 and d.diag, 120), "predictor not up"
        sent_at: dict[int, float] = {}
        next_id = [0]

        def send(_k: int = 0) -> int:
            bid = next_id[0]
            next_id[0] += 1
            pair, off = pool[bid % len(pool)], offsets[bid % len(pool)]
            for t in kinds:  # the image batch first, then the output that completes it
                buf = bytearray(pair[t])
                struct.pack_into("<Q", buf, off[t], bid)
                pubs[t].publish(bytes(buf))
            sent_at[bid] = time.perf_counter()
            return bid

        # warm-up and capacity
        for _ in range(3):
            b = send()
            assert d.spin_until(lambda: b in answered, 60), f"no answer in warm-up: {d.diag}"
        burst = [send() for _ in range(8)]  # within qos_depth (10): a longer burst overwrites DDS history
        assert d.spin_until(lambda: all(b in answered for b in burst), 120), f"burst not answered: {d.diag}"
        t = sorted(answered[b] for b in burst)
        capacity = (len(t) - 1) / (t[-1] - t[0])
        rss0, _ = rss_kib(proc.pid)
        d.spin_for(1.5)
        drops0 = int(d.diag.get("dropped", 0))
        received0 = int(d.diag["received"])

        # overload
        first = next_id[0]
        n = d.paced(args.factor * capacity, args.seconds, send)
        over = range(first, first + n)
        queue = int(d.diag.get("queued", 0) or 0)
        d.spin_for(32 / capacity + 5)  # the queue (32) drains
        d.spin_for(1.5)
        drops_over = int(d.diag["dropped"]) - drops0
        received = int(d.diag["received"]) - received0  # both halves of each batch
        last_drop = d.diag.get("last_drop", "")
        got = [b for b in over if b in answered]
        lat_over = [answered[b] - sent_at[b] for b in got]
        in_order = all(a < b for a, b in zip(order, order[1:]))
        # recovery
        first_r = next_id[0]
        nr = d.paced(0.5 * capacity, args.recovery, send)
        rec = range(first_r, first_r + nr)
        d.spin_until(lambda: all(b in answered for b in rec), 30)
        d.spin_for(1.5)
        drops_rec = int(d.diag["dropped"]) - drops0 - drops_over
        rss1, hwm = rss_kib(proc.pid)
        return {
            "node": "predictor", "config": "config/geocond.yaml (refinement gated, queue_size 32)",
            "capacity_hz": round(capacity, 2), "overload_rate_hz": round(args.factor * capacity, 2),
            "overload_s": args.seconds, "sent": n, "halves_received_by_node": received,
            "answered": len(got), "dropped_counted": drops_over, "uncounted_losses": n - len(got) - drops_over, "queued_at_end_of_overload": queue,
            "last_drop": last_drop, "answered_in_order": in_order,
            "latency_overload": _pct(lat_over),
            "latency_bound_ms": round((32 + 1) / capacity * 1e3, 1),
            "rss_start_mib": round(rss0 / 1024, 1), "rss_end_mib": round(rss1 / 1024, 1),
            "rss_peak_mib": round(hwm / 1024, 1),
            "recovery": {"rate_hz": round(0.5 * capacity, 2), "sent": nr, "answered": sum(b in answered for b in rec),
                         "new_drops": drops_rec, "latency": _pct([answered[b] - sent_at[b] for b in rec if b in answered])},
        }
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        d.close()


# --------------------------------------------------------------------------- pose graph
WINDOW = 200


def _rotation(f: int) -> np.ndarray:
    """Ground-truth world-to-camera rotation of frame ``f``: a smooth closed-form path."""
    from geocond_core.geometry import so3_exp

    return so3_exp(np.array([[0.3 * np.sin(0.011 * f), 0.02 * f, 0.2 * np.sin(0.013 * f)]]))[0]


def _edge_array(k: int) -> bytes:
    """CDR of edge array ``k``: frames 3k .. 3k+4, all 10 pairs, 1 degree rotation noise."""
    from rclpy.serialization import serialize_message

    from geocond_core.geometry import make_se3, so3_exp
    from geocond_ros.conversions import matrix_to_transform
    from msg_defs.msg import EdgeReliability, EdgeReliabilityArray

    rng = np.random.default_rng(k)
    msg = EdgeReliabilityArray(batch_id=k, model_id="bench", failure_threshold_deg=30.0)
    msg.header.stamp.sec = k
    frames = range(3 * k, 3 * k + 5)
    R = {f: _rotation(f) for f in frames}
    for a in frames:
        for b in frames:
            if a >= b:
                continue
            u = float(rng.uniform(0.1, 2.0))
            noise = so3_exp(rng.normal(size=(1, 3)) * np.radians(1.0))[0]
            tf = matrix_to_transform(make_se3(noise @ R[b] @ R[a].T, np.array([1.0, 0.0, 0.0])))
            e = EdgeReliability(frame_i=a, frame_j=b, uncertainty=u, weight=float(np.exp(-u)), gate=0.2,
                                failure_probability=0.05, decision=EdgeReliability.KEEP, ff_j_from_i=tf,
                                refined_j_from_i=tf, features=[1.0] * 7)
            msg.edges.append(e)
    return serialize_message(msg)


def bench_pose_graph(args) -> dict:
    from rclpy.serialization import deserialize_message

    from geocond_ros.nodes.pose_graph import EdgeGraph
    from geocond_ros.qos import output_qos
    from msg_defs.msg import EdgeReliabilityArray, PoseGraphEstimate

    warm = WINDOW // 3 + 20
    arrays = [_edge_array(k) for k in range(warm)]
    proc = _start("pose_graph", "-p", f"pose_graph:window:={WINDOW}")  # node-qualified: beats the file
    d = Driver("pose_graph", "bench_overload")
    try:
        qos = output_qos(10)
        pub = d.node.create_publisher(EdgeReliabilityArray, "/geocond/edges", qos)
        est: list[tuple[float, int, int, int]] = []  # (received, last array covered, edges_used, frames)
        d.node.create_subscription(PoseGraphEstimate, "/geocond/pose_graph",
                                   lambda m: est.append((time.perf_counter(), int(m.header.stamp.sec),
                                                         int(m.edges_used), len(m.frame_ids))), qos)
        assert d.spin_until(lambda: pub.get_subscription_count() >= 1 and d.diag, 120), "pose_graph not up"
        sent_at: list[float] = []

        def send(_k: int = 0) -> None:
            k = len(sent_at)
            sent_at.append(time.perf_counter())
            pub.publish(arrays[k])

        per = []
        for k in range(warm):  # fill the window, one array at a time
            t0 = time.perf_counter()
            send()
            assert d.spin_until(lambda: est and est[-1][1] >= k, 30), f"no estimate for array {k}"
            per.append(time.perf_counter() - t0)
        capacity = 1.0 / float(np.median(per[-20:]))
        rate = args.factor * capacity
        need = len(sent_at) + int(rate * args.seconds) + int(0.5 * capacity * args.recovery) + 2
        arrays += [_edge_array(k) for k in range(len(arrays), need)]  # prepared before the clock runs
        d.spin_for(1.5)
        coalesced0 = int(d.diag.get("coalesced", 0))
        received0 = int(d.diag["received"])
        rss0, _ = rss_kib(proc.pid)
        first = len(sent_at)
        n = d.paced(rate, args.seconds, send)
        last = first + n - 1
        d.spin_until(lambda: est and est[-1][1] >= last, 30)
        d.spin_for(1.5)
        coalesced = int(d.diag["coalesced"]) - coalesced0
        received = int(d.diag["received"]) - received0

        def latencies(lo: int, hi: int) -> tuple[list[float], int]:
            stamps = np.array([e[1] for e in est])
            times = np.array([e[0] for e in est])
            lat, missing = [], 0
            for k in range(lo, hi + 1):
                idx = np.flatnonzero(stamps >= k)
                idx = idx[times[idx] >= sent_at[k]]
                if idx.size == 0:
                    missing += 1
                else:
                    lat.append(float(times[idx[0]] - sent_at[k]))
            return lat, missing

        lat_over, missing_over = latencies(first, last)
        first_r = len(sent_at)
        nr = d.paced(0.5 * capacity, args.recovery, send)
        last_r = first_r + nr - 1
        d.spin_until(lambda: est and est[-1][1] >= last_r, 30)
        d.spin_for(1.5)
        lat_rec, missing_rec = latencies(first_r, last_r)
        coalesced_rec = int(d.diag["coalesced"]) - coalesced0 - coalesced
        rss1, hwm = rss_kib(proc.pid)
        graph = EdgeGraph(WINDOW)  # what the node should hold: every array sent, replayed here
        for raw in arrays[:len(sent_at)]:
            for e in deserialize_message(raw, EdgeReliabilityArray).edges:
                graph.add(int(e.frame_i), int(e.frame_j), np.eye(3), float(e.weight), float(e.uncertainty))
        final = est[-1]
        return {
            "node": "pose_graph", "config": f"config/geocond.yaml, window {WINDOW} frames, chordal_lm",
            "capacity_hz": round(capacity, 1), "overload_rate_hz": round(rate, 1), "overload_s": args.seconds,
            "sent": n, "received_by_node": received, "uncounted_losses": n - received,
            "estimates": sum(1 for e in est if e[1] >= first and e[1] <= last),
            "arrays_coalesced": coalesced, "arrays_dropped": int(d.diag.get("dropped", 0)),
            "arrays_not_covered_by_an_estimate": missing_over,
            "final_frames": final[3], "expected_frames": len(graph.node_order),
            "final_edges_used": final[2], "expected_edges": len(graph.edges),
            "rejected": int(d.diag.get("rejected", 0)),
            "latency_overload": _pct(lat_over),
            "rss_start_mib": round(rss0 / 1024, 1), "rss_end_mib": round(rss1 / 1024, 1),
            "rss_peak_mib": round(hwm / 1024, 1),
            "recovery": {"rate_hz": round(0.5 * capacity, 1), "sent": nr, "not_covered": missing_rec,
                         "coalesced": coalesced_rec, "latency": _pct(lat_rec)},
        }
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        d.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="overload duration per node (s)")
    ap.add_argument("--factor", type=float, default=3.0, help="overload rate / measured capacity")
    ap.add_argument("--recovery", type=float, default=20.0, help="recovery phase at 0.5 x capacity (s)")
    ap.add_argument("--only", choices=("predictor", "pose_graph"), default=None)
    args = ap.parse_args(argv)
    os.environ.setdefault("ROS_DOMAIN_ID", "92")
    out = {"benchmark": "overload", "factor": args.factor}
    if args.only in (None, "predictor"):
        out["predictor"] = bench_predictor(args)
    if args.only in (None, "pose_graph"):
        out["pose_graph"] = bench_pose_graph(args)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
