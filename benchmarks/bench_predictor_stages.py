"""Where the predictor's time goes: its per-batch stages timed in-process (no DDS, no threads).

The same 5-frame 518 x 392 batches as ``bench_predictor.py`` (refinement off), through the calls
the node makes, each timed separately (median over ``--runs`` after 10 warm-up runs). As in the
node, every run starts from freshly received bytes (a new copy of one of 8 serialised batches in
turn), so the stages read memory the way they do on a live stream, not one message hot in cache:
decoding the raw CDR (rosbags typestore, as the node does, and rclpy's message classes for
comparison), ImageBatch -> arrays, BackboneOutput -> ``Prediction`` (conversion and
validation), conditioning features, the whole assessment (features + head + decisions), the
edge message, the markers message, and serialising both. Prints one JSON object.

    python benchmarks/bench_predictor_stages.py [--runs 100]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from bench_predictor import _batch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100)
    args = ap.parse_args()

    import torch
    from rclpy.serialization import deserialize_message, serialize_message

    from geocond_core.learn.features import conditioning_features
    from geocond_core.learn.head import load_checkpoint
    from geocond_core.control.decisions import DecisionPolicy, assess
    from geocond_ros.conversions import backbone_output_to_prediction, image_batch_to_arrays, make_header
    from geocond_ros.edges import assess_batch, edge_array_cdr, markers_message, resolve_covariance_model
    from geocond_ros.memory import retain_freed_memory
    from geocond_ros.nodes.predictor import DEFAULT_MODEL
    from geocond_ros.typestore import decode_cdr
    from msg_defs.msg import BackboneOutput

    allocator = retain_freed_memory()  # as the node does by default
    torch.set_num_threads(1)
    model = load_checkpoint(DEFAULT_MODEL)
    policy = DecisionPolicy().for_model(model)  # the checkpoint's gate threshold and calibration, as the node
    model_id = model.model_id
    cov_model = resolve_covariance_model(DEFAULT_MODEL, "", model_id)  # the covariance sidecar, as the node
    raws = [(bytes(serialize_message(ib)), bytes(serialize_message(bo))) for ib, bo in map(_batch, range(8))]
    names = ["decode_rosbags", "decode_rclpy_backbone_output", "image_batch_arrays", "conversion", "features",
             "assess", "edge_array_cdr", "markers_message", "serialize_markers"]
    rows = []
    for k in range(args.runs + 10):
        raw_ib, raw_bo = (bytes(memoryview(r)) for r in raws[k % len(raws)])  # a new buffer, as received
        t = [time.perf_counter()]
        mb, mo = decode_cdr(raw_ib, "msg_defs/msg/ImageBatch"), decode_cdr(raw_bo, "msg_defs/msg/BackboneOutput")
        t.append(time.perf_counter())
        deserialize_message(raw_bo, BackboneOutput)
        t.append(time.perf_counter())
        image_batch_to_arrays(mb)
        t.append(time.perf_counter())
        pred = backbone_output_to_prediction(mo)
        t.append(time.perf_counter())
        conditioning_features(pred, stride=8)
        t.append(time.perf_counter())
        assess(pred, model, policy, stride=8)
        t.append(time.perf_counter())
        result = assess_batch(mb, mo, model, policy, "off", stride=8)  # (untimed: the stages above)
        header = make_header(mo.header.stamp, mo.header.frame_id)
        t.append(time.perf_counter())
        edge_array_cdr(header, result, model_id, cov_model)  # the bytes the node publishes
        t.append(time.perf_counter())
        markers = markers_message(header, result)
        t.append(time.perf_counter())
        serialize_message(markers)
        t.append(time.perf_counter())
        d = np.diff(t)
        rows.append(np.delete(d, 6))  # drop the untimed assess_batch interval
    med = np.median(np.array(rows[10:]), axis=0) * 1e3
    out = {"benchmark": "predictor_stages", "batch": "5 frames, 518x392 depth+confidence, refinement off",
           "runs": args.runs, "allocator": allocator, "median_ms": {n: round(float(v), 3) for n, v in zip(names, med)}}
    out["median_ms"]["head_and_decisions"] = round(out["median_ms"]["assess"] - out["median_ms"]["features"], 3)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
