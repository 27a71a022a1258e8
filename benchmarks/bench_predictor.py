"""Predictor node latency and throughput over DDS on loopback (real node, real messages).

A driver node publishes matched ``ImageBatch`` + ``BackboneOutput`` pairs of 5 frames with
518 x 392 depth/confidence (refinement off, the deployed path) to a predictor running in its
own process, and subscribes to its ``EdgeReliabilityArray`` output.

* node latency: the predictor's own measurement on ``/diagnostics`` (from receiving the
  ``BackboneOutput`` that completes a batch to publishing its edges), one batch at a time —
  target median <= 8 ms, p99 <= 15 ms (issue 19); and the end-to-end round trip seen by the driver
  (publish -> edges received, adding DDS transport of the 8 MB output both ways);
* throughput: batches published back to back at increasing rates for a few seconds each; the
  highest rate with zero drops (every batch answered) — target >= 20 batches/s.
Prints one JSON object. ``--param NAME:=VALUE`` passes extra predictor parameters (A/B runs,
e.g. ``--param retain_freed_memory:=false``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from driver import Driver

ROOT = Path(__file__).resolve().parents[1]


def _batch(k: int, S: int = 5, H: int = 392, W: int = 518):
    from geocond_core.prediction import Prediction
    from geocond_core.geometry import axis_angle_to_matrix, make_se3
    from geocond_ros.conversions import make_header, make_image_batch, prediction_to_backbone_output

    rng = np.random.default_rng(k)
    R = axis_angle_to_matrix(np.tile([0.0, 1.0, 0.0], (S, 1)), np.linspace(0, 12, S))
    T = make_se3(R, np.stack([np.linspace(0, 0.6, S), np.zeros(S), np.zeros(S)], 1))
    T[0] = np.eye(4)
    K = np.array([[400.0, 0, (W - 1) / 2], [0, 400.0, (H - 1) / 2], [0, 0, 1]])
    depth = rng.uniform(2.0, 4.0, (S, H, W)).astype(np.float32)
    pred = Prediction.from_arrays(T, K, depth, confidence=np.full((S, H, W), 0.8, np.float32),
                                  frame_ids=np.arange(S) + 10 * k, backbone="bench")
    images = [np.zeros((240, 320, 3), np.uint8) for _ in range(S)]
    K_img = K.copy()
    ib = make_image_batch(k, pred.frame_ids, images, K_img, 0)
    bo = prediction_to_backbone_output(pred, k, make_header(0, "world"), 0.0)
    return ib, bo


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--param", action="append", default=[], metavar="NAME:=VALUE",
                    help="extra predictor parameter, e.g. retain_freed_memory:=false (repeatable)")
    args = ap.parse_args()
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from msg_defs.msg import BackboneOutput, EdgeReliabilityArray, ImageBatch

    os.environ.setdefault("ROS_DOMAIN_ID", "91")
    pred_proc = subprocess.Popen([sys.executable, "-m", "geocond_ros.nodes.predictor", "--refinement", "off",
                                  "--cache-size", "64", "--ros-args", "-p", "queue_size:=64", "-p", "qos_depth:=64",
                                  *[x for p in args.param for x in ("-p", p)]],
                                 cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    d = Driver("predictor")
    qos = QoSProfile(depth=64, reliability=ReliabilityPolicy.RELIABLE)
    pub_b = d.node.create_publisher(ImageBatch, "/geocond/image_batch", qos)
    pub_o = d.node.create_publisher(BackboneOutput, "/geocond/backbone_output", qos)
    got: dict[int, float] = {}
    d.node.create_subscription(EdgeReliabilityArray, "/geocond/edges",
                               lambda m: got.setdefault(int(m.batch_id), time.perf_counter()), qos)
    msgs = [_batch(k) for k in range(8)]
    try:
        d.spin_until(lambda: pub_o.get_subscription_count() > 0 and d.node.count_publishers("/geocond/edges") > 0, 60)
        time.sleep(1.0)
        bid = 0
        lat = []
        for k in range(120):  # latency, one at a time
            ib, bo = msgs[k % len(msgs)]
            ib.batch_id = bo.batch_id = bid
            pub_b.publish(ib)
            d.ex.spin_once(timeout_sec=0.0)
            t0 = time.perf_counter()
            pub_o.publish(bo)
            d.spin_until(lambda: bid in got, 5.0)
            if bid in got and k >= 20:  # first 20: warm-up
                lat.append(got[bid] - t0)
            bid += 1
        lat_ms = np.array(lat) * 1e3
        d.spin_for(2.5)  # the next /diagnostics report covers every latency sample
        node_lat = {k: d.diag.get(k) for k in ("latency_median_ms", "latency_p99_ms", "latency_samples", "allocator")}
        best_rate, rates = 0.0, {}
        for rate in (10, 20, 30, 40, 60):
            first = bid

            def send(k: int, first: int = first) -> None:
                ib, bo = msgs[k % len(msgs)]
                ib.batch_id = bo.batch_id = first + k
                pub_b.publish(ib)
                pub_o.publish(bo)

            n = d.paced(rate, 3.0, send)
            bid += n
            d.spin_until(lambda: all(b in got for b in range(first, bid)), 3.0)
            answered = sum(b in got for b in range(first, bid))
            rates[str(rate)] = {"sent": n, "answered": answered}
            if answered == n:
                best_rate = float(rate)
            else:
                break
        print(json.dumps({"benchmark": "predictor", "batch": "5 frames, 518x392 depth+confidence, refinement off",
                          "node_latency_median_ms": float(node_lat["latency_median_ms"] or "nan"),
                          "node_latency_p99_ms": float(node_lat["latency_p99_ms"] or "nan"),
                          "node_latency_samples": int(node_lat["latency_samples"] or 0),
                          "end_to_end_median_ms": round(float(np.median(lat_ms)), 2),
                          "end_to_end_p99_ms": round(float(np.percentile(lat_ms, 99)), 2),
                          "end_to_end_samples": len(lat), "extra_params": args.param,
                          "allocator": node_lat["allocator"] or "default",
                          "target_median_ms": 8, "target_p99_ms": 15,
                          "max_rate_without_drops_hz": best_rate, "target_rate_hz": 20, "rates": rates}))
    finally:
        pred_proc.terminate()
        pred_proc.wait(timeout=30)
        d.close()


if __name__ == "__main__":
    main()
