"""AssessEdges service round trip over DDS on loopback (real assessor node, real client, real tuple).

A client node calls the assessor (its own process) with one rendered 5-frame tuple (320 x 240 rgb8
images + CameraInfo, ``geocond_core.data.synth.render_scene``), one call at a time, ``--calls`` times
after ``--warmup`` calls. Per call: the round trip seen by the client (call -> answer), the backbone
time inside it (``response.backbone_time``, measured by the node around its backbone pass) and their
difference: conversion, features, head, decisions, refinement when it ran, covariances, and DDS
transport of the request and the answer -- target median <= 15 ms (issue 18: "backbone time +
<= 15 ms"). ``response.assessment_time`` (inside the node) splits that difference into the node's
work and the transport. ``--backbone-output``: send the classical backbone's output of the tuple
instead (no backbone pass in the call, no refinement without images). ``--param NAME:=VALUE``
passes extra assessor parameters (e.g. ``refinement:=off``). Prints one JSON object.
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


def _stats(seconds: list[float]) -> dict[str, float]:
    ms = np.asarray(seconds) * 1e3
    return {"median_ms": round(float(np.median(ms)), 2), "p99_ms": round(float(np.percentile(ms, 99)), 2)}


def _request(use_output: bool):
    from geocond_core.data.synth import render_scene
    from geocond_ros.conversions import make_header, make_image_batch, prediction_to_backbone_output
    from msg_defs.srv import AssessEdges

    scene = render_scene("indoor", 5, "forward", seed=3)
    ids = [10, 11, 12, 13, 14]
    batch = make_image_batch(1, ids, list(scene.images), scene.K, 0, frame_id="cam")
    req = AssessEdges.Request(header=batch.header, batch_id=1)
    if use_output:
        from geocond_core.backbones.classical import ClassicalBackbone

        pred = ClassicalBackbone()(list(scene.images), scene.K, ids)
        req.backbone_output = prediction_to_backbone_output(pred, 1, make_header(batch.header.stamp, "cam_world"), 0.0)
    else:
        req.images, req.camera_info, req.frame_ids = batch.images, batch.camera_info, batch.frame_ids
    return req


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=20, help="measured calls (>= 20)")
    ap.add_argument("--warmup", type=int, default=2, help="calls before measuring")
    ap.add_argument("--backbone-output", action="store_true", help="send a BackboneOutput instead of images")
    ap.add_argument("--param", action="append", default=[], metavar="NAME:=VALUE",
                    help="extra assessor parameter, e.g. refinement:=off (repeatable)")
    args = ap.parse_args()
    if args.calls < 20:
        ap.error("--calls: at least 20 (a p99 needs samples)")
    from msg_defs.srv import AssessEdges

    os.environ.setdefault("ROS_DOMAIN_ID", "93")
    proc = subprocess.Popen([sys.executable, "-m", "geocond_ros.nodes.assessor", "--ros-args",
                             *[x for p in args.param for x in ("-p", p)]],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    d = Driver("assessor", "bench_assess_client")
    try:
        req = _request(args.backbone_output)
        client = d.node.create_client(AssessEdges, "/geocond/assess_edges")
        if not d.spin_until(client.service_is_ready, 120):
            raise SystemExit("assessor: service not ready within 120 s")
        rt, bb, node = [], [], []
        refined = decisions = None
        for k in range(args.warmup + args.calls):
            t0 = time.perf_counter()
            future = client.call_async(req)
            d.spin_until(future.done, 120)
            t = time.perf_counter() - t0
            resp = future.result()
            if resp is None or not resp.success:
                raise SystemExit(f"call {k} failed: {None if resp is None else resp.message}")
            if k >= args.warmup:
                rt.append(t)
                bb.append(resp.backbone_time)
                node.append(resp.assessment_time)
            refined = sum(e.refined for e in resp.edges.edges)
            decisions = [int(e.decision) for e in resp.edges.edges]
        rest = [a - b for a, b in zip(rt, bb)]
        transport = [a - b - c for a, b, c in zip(rt, bb, node)]
        print(json.dumps({
            "benchmark": "assess_service",
            "tuple": "5 frames 320x240 rgb8 + CameraInfo (render_scene indoor/forward seed 3)"
                     + (", sent as the classical BackboneOutput" if args.backbone_output else ", classical backbone"),
            "calls": len(rt), "edges": len(decisions), "refined_edges": refined, "decisions": decisions,
            "round_trip": _stats(rt), "backbone": _stats(bb), "round_trip_minus_backbone": _stats(rest),
            "node_assessment": _stats(node), "transport_and_client": _stats(transport),
            "target_round_trip_minus_backbone_ms": 15, "extra_params": args.param,
            "load_average": list(os.getloadavg())}))
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        d.close()


if __name__ == "__main__":
    main()
