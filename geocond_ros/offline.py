"""Offline evaluation of a bag without a ROS graph: ``geocond eval BAG``.

Reads the bag's ``ImageBatch``, ``BackboneOutput`` and ``FramePoses`` ground truth (matched by
``batch_id``), runs exactly the predictor's code (:func:`geocond_ros.edges.assess_batch`, and the
same ``EdgeReliabilityArray`` construction, passed through CDR so float32 rounding is identical
too), and summarises
the run against ground truth (:func:`geocond_core.evaluation.run_summary.summarize_run`). The live graph
on the same bag produces equal per-edge outputs and summary (``tests/ros/test_equivalence.py``).
"""

from __future__ import annotations

import argparse
import csv
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from geocond_core.learn.head import GeoCondModel
from geocond_core.control.decisions import DECISION_NAMES, DecisionPolicy
from geocond_core.evaluation.run_summary import edge_errors, summarize_run

__all__ = ["BAG_TOPICS", "BagRun", "read_bag_batches", "evaluate_bag", "ground_truth_from_bag", "lost_flags_from_bag",
           "concat_edges", "write_run_report", "EVAL_SOURCE"]

BAG_TOPICS = {"batch": "/geocond/image_batch", "output": "/geocond/backbone_output", "gt": "/geocond/ground_truth"}


def is_bag(path: Path) -> bool:
    return path.suffix == ".mcap" or (path.is_dir() and (any(path.glob("*.mcap")) or (path / "metadata.yaml").is_file()))


class RepeatedBatchWarning(UserWarning):
    """A bag (folder) holds the same batch message more than once; the copies were skipped."""


def read_bag_batches(bag: str | Path, topics: dict[str, str] = BAG_TOPICS) -> Iterator[dict[str, Any]]:
    """Yield ``{"batch", "output", "gt"}`` messages per batch id, in bag order of the outputs; decoded
    as the predictor node decodes them (:func:`geocond_ros.typestore.decode_cdr`, rosbags messages).

    A topic recorded with another message type than expected is refused naming both types. A
    message repeated byte for byte (two copies of one bag in a folder, a looped replay) is counted
    once, with a :class:`RepeatedBatchWarning`; a batch id whose messages differ is refused
    (``ValueError``): two runs cannot be told apart by batch id."""
    import hashlib
    import warnings

    from geocond_ros.bag import BagReader
    from geocond_ros.typestore import decode_cdr

    types = {"batch": "msg_defs/msg/ImageBatch", "output": "msg_defs/msg/BackboneOutput", "gt": "msg_defs/msg/FramePoses"}
    by_topic = {t: k for k, t in topics.items()}
    pending: dict[int, dict[str, Any]] = {}
    reader = BagReader(bag)
    for topic, kind in by_topic.items():
        info = reader.topics.get(topic)
        if info is not None and info.msgtype != types[kind]:
            raise ValueError(f"{bag}: topic {topic} holds {info.msgtype} messages, expected {types[kind]}")
    seen: dict[tuple[str, int], bytes] = {}
    repeated = 0
    for m in reader.messages(list(topics.values())):
        kind = by_topic[m.topic]
        data = bytes(m.data)
        msg = decode_cdr(data, types[kind])
        key, digest = (kind, int(msg.batch_id)), hashlib.sha1(data).digest()
        if key in seen:
            if seen[key] != digest:
                raise ValueError(f"{bag}: batch {msg.batch_id} has two different {types[kind]} messages on "
                                 f"{m.topic} (two runs in one folder?); evaluate each bag on its own")
            repeated += 1
            continue
        seen[key] = digest
        entry = pending.setdefault(int(msg.batch_id), {})
        entry[kind] = msg
        if "batch" in entry and "output" in entry and "gt" in entry:
            yield pending.pop(int(msg.batch_id))
    if repeated:
        warnings.warn(f"{bag}: {repeated} repeated message(s) skipped (the same batch twice: two copies of one bag "
                      "in the folder?); each batch is counted once", RepeatedBatchWarning, stacklevel=2)
    if reader.issues:
        raise ValueError(f"{bag}: damaged bag: " + "; ".join(str(i) for i in reader.issues))


def ground_truth_from_bag(bag: str | Path) -> dict[int, np.ndarray]:
    """Frame id -> ground-truth camera-from-world (4, 4) from the bag's ``FramePoses``."""
    from geocond_ros.conversions import pose_to_matrix

    gt: dict[int, np.ndarray] = {}
    for entry in read_bag_batches(bag):
        for fid, pose in zip(entry["gt"].frame_ids, entry["gt"].cam_from_world):
            gt[int(fid)] = pose_to_matrix(pose)
    return gt


def lost_flags_from_bag(bag: str | Path) -> dict[int, dict[int, bool]]:
    """Batch id -> frame id -> the backbone's own ``lost`` flag, from the bag's ``BackboneOutput``."""
    return {int(entry["output"].batch_id): {int(f): bool(x) for f, x in zip(entry["output"].frame_ids,
                                                                             entry["output"].lost)}
            for entry in read_bag_batches(bag)}


def concat_edges(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


@dataclass
class BagRun:
    """Per-edge arrays of a run (keys of :func:`geocond_ros.edges.edges_from_message`), ground truth
    by frame id and the summary."""

    edges: dict[str, np.ndarray]
    gt: dict[int, np.ndarray]
    summary: dict[str, Any]


def evaluate_bag(bag: str | Path, model: GeoCondModel, policy: DecisionPolicy = DecisionPolicy(),
                 refinement: str = "gated", stride: int | None = None, covariance_model: Any = None) -> BagRun:
    """Run the predictor's computation over every batch of ``bag`` and summarise it (``covariance_model``:
    as the predictor's, :func:`geocond_ros.edges.resolve_covariance_model`)."""
    from rclpy.serialization import deserialize_message, serialize_message

    from geocond_ros.conversions import make_header, pose_to_matrix
    from geocond_ros.edges import assess_batch, edge_array_message, edges_from_message, uses_ba_covariance
    from msg_defs.msg import EdgeReliabilityArray

    parts, gt, lost, model_id = [], {}, {}, model.model_id
    for entry in read_bag_batches(bag):
        lost[int(entry["output"].batch_id)] = {int(f): bool(x) for f, x in zip(entry["output"].frame_ids,
                                                                               entry["output"].lost)}
        result = assess_batch(entry["batch"], entry["output"], model, policy, refinement, stride=stride,
                              ba_covariance=uses_ba_covariance(covariance_model))
        header = entry["output"].header
        msg = edge_array_message(make_header(header.stamp, header.frame_id), result, model_id, covariance_model)
        # through CDR, as a subscriber receives it (float32 fields rounded the same way)
        msg = deserialize_message(serialize_message(msg), EdgeReliabilityArray)
        parts.append(edges_from_message(msg))
        for fid, pose in zip(entry["gt"].frame_ids, entry["gt"].cam_from_world):
            gt[int(fid)] = pose_to_matrix(pose)
    if not parts:
        raise ValueError(f"{bag}: no complete batch (needs {', '.join(BAG_TOPICS.values())})")
    edges = concat_edges(parts)
    return BagRun(edges, gt, summarize_run(edges, gt, lost))


def edge_table_rows(run: BagRun) -> list[dict[str, Any]]:
    """One dict per edge: batch, frames, decision, u, g, p_fail, weight, FF error vs ground truth."""
    e = run.edges
    err = edge_errors(e["frame_ids"], e["T_ff"], run.gt)
    return [{"batch": int(e["batch_id"][k]), "i": int(e["frame_ids"][k, 0]), "j": int(e["frame_ids"][k, 1]),
             "decision": DECISION_NAMES[int(e["decision"][k])], "u": float(e["u"][k]), "g": float(e["g"][k]),
             "p_fail": float(e["p_fail"][k]), "weight": float(e["weight"][k]), "err_ff_deg": float(err[k])}
            for k in range(len(err))]


def format_summary(summary: dict[str, Any]) -> list[str]:
    """The compact summary as text lines (the rotation-averaging table: every method on the same frames)."""
    from geocond_core.evaluation.run_summary import POSE_GRAPH_LABELS

    a, auc30 = summary["ause"], summary["auc30"]
    lines = [f"{summary['n_batches']} batches, {summary['n_edges']} edges: " +
             ", ".join(f"{k} {v}" for k, v in summary["decisions"].items()),
             f"AUSE (lower is better): GeoCond {a['geocond']:.3f} | native confidence {a['native']:.3f}"
             + (f" | backbone flag {a['backbone_flag']:.3f}" if "backbone_flag" in a else "")]
    if "ause_unflagged" in summary:
        un = summary["ause_unflagged"]
        lines.append(f"  on the {un['n']} edges the backbone did not flag ({summary['n_flagged_edges']} flagged): "
                     + (f"GeoCond {un['geocond']:.3f} | native confidence {un['native']:.3f}" if "geocond" in un
                        else "too few to rank"))
    lines.append("AUC@30: " + " | ".join(f"{k} {v:.1f}" for k, v in auc30.items()))
    ra = summary.get("rotation_averaging")
    if ra:
        n = next(iter(ra.values()))["n"]
        lines += [f"rotation averaging, median global error over the same {n} frames (unlocalised = 180 deg), "
                  "coverage within 5 / 10 deg:"]
        lines += [f"  {POSE_GRAPH_LABELS[m]:<30} {r['median']:8.3f} deg   {100 * r['within_5']:5.1f}% / "
                  f"{100 * r['within_10']:5.1f}%" for m, r in ra.items()]
    return lines


def write_run_report(out: str | Path, run: BagRun, title: str, command: str = "") -> Path:
    """``report.md``, ``metrics.json`` (the summary) and ``edges.csv`` in ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(run.summary, indent=2, sort_keys=True) + "\n")
    rows = edge_table_rows(run)
    with open(out / "edges.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    lines = [f"# {title}", ""] + ([f"Regenerate with `{command}`.", ""] if command else [])
    lines += ["```"] + format_summary(run.summary) + ["```", "", "| batch | i | j | decision | u | g | P(fail) | weight | FF err (deg) |",
                                                          "|---|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['batch']} | {r['i']} | {r['j']} | {r['decision']} | {r['u']:.2f} | {r['g']:.2f} | "
              f"{r['p_fail']:.2f} | {r['weight']:.2f} | {r['err_ff_deg']:.1f} |" for r in rows]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    return out / "report.md"


class _BagEvalSource:
    """``geocond eval BAG``: the entry point ``geocond.eval_sources`` -> ``bag``."""

    name = "bag"

    @staticmethod
    def accepts(path: Path) -> bool:
        return is_bag(Path(path))

    @staticmethod
    def run(args: argparse.Namespace) -> int:
        from geocond_core.learn.head import load_checkpoint

        from geocond_ros.edges import resolve_covariance_model

        model = load_checkpoint(args.model)
        cov_model = resolve_covariance_model(args.model, "", model.model_id)  # as the predictor's default
        run = evaluate_bag(args.data, model, refinement=getattr(args, "refinement", "gated"), covariance_model=cov_model)
        report = write_run_report(args.report, run, args.title or f"GeoCond on bag {Path(args.data).name}",
                                  command=f"geocond eval {args.data} --report {args.report}")
        print("\n".join(format_summary(run.summary)))
        print(f"report {report}")
        return 0


EVAL_SOURCE = _BagEvalSource()
