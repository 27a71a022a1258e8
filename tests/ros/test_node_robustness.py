"""Real predictor and pose_graph processes fed valid messages interleaved with bad ones (issue 9).

Every message is published, acknowledged by the node's DDS reader, and its effect awaited before
the next goes out, so the test checks message by message, without timing assumptions:

* a VALID message produces its output (an edge array per valid batch; a pose-graph estimate
  holding the valid edges) -- zero valid messages lost;
* a BAD one (raw CDR garbage, NaN depth, S mismatch between fields, mismatched frame ids, a
  non-unit quaternion, an unknown encoding, a duplicate batch id; for the pose graph NaN
  uncertainty, a bad quaternion, out-of-range or equal frame ids, NaN weight, an unknown
  decision) raises the node's ``rejected`` count on ``/diagnostics`` by exactly one, with
  ``last_rejection`` naming the offending field; batch halves that never match are counted in
  ``dropped``;
* the node is alive at the end, has counted every message it received, and exits 0 on SIGTERM.

Plus seeded random CDR damage (byte flips, truncations) fed to a live predictor, each mutant
followed by a valid batch that must be answered.
"""

from __future__ import annotations

import array
import contextlib
import math
import platform
import re
import struct
from pathlib import Path

import numpy as np
import pytest
from rclpy.duration import Duration
from rclpy.serialization import deserialize_message, serialize_message

from node_harness import Probe, keep_edge, start_node, stop

from geocond_core.geometry import quat_to_matrix, so3_exp
from geocond_ros.qos import output_qos
from msg_defs.msg import (BackboneOutput, EdgeReliability, EdgeReliabilityArray, ImageBatch,
                          PoseGraphEstimate)

ROOT = Path(__file__).resolve().parents[2]
BAG = ROOT / "bags" / "demo"
WAIT = 60.0  # generous: the machine may be busy; every wait ends as soon as its condition holds
GARBAGE = bytes(range(7, 250, 3)) * 3


def _bag_batches(n: int) -> dict[int, dict[str, bytes]]:
    """Raw CDR of the first ``n`` complete (ImageBatch, BackboneOutput) pairs of the bundled bag."""
    from geocond_ros.bag import BagReader

    kinds = {"/geocond/image_batch": ("batch", ImageBatch), "/geocond/backbone_output": ("output", BackboneOutput)}
    out: dict[int, dict[str, bytes]] = {}
    for m in BagReader(BAG).messages(list(kinds)):
        kind, cls = kinds[m.topic]
        bid = int(deserialize_message(bytes(m.data), cls).batch_id)
        out.setdefault(bid, {})[kind] = bytes(m.data)
        if sum(len(v) == 2 for v in out.values()) >= n:
            break
    return {b: v for b, v in out.items() if len(v) == 2}


def _renumbered(raw: bytes, cls: type, batch_id: int, edit=None) -> bytes:
    msg = deserialize_message(raw, cls)
    msg.batch_id = batch_id
    if edit is not None:
        edit(msg)
    return serialize_message(msg)


class _Sender:
    """Probe publishers on the node's input topics; every publish waits for the acknowledgement."""

    def __init__(self, probe: Probe, topics: dict[str, type], proc) -> None:
        self.probe, self.proc = probe, proc
        self.pubs = {t: probe.node.create_publisher(cls, t, output_qos(10)) for t, cls in topics.items()}
        self.sent = 0
        assert probe.spin_until(lambda: all(p.get_subscription_count() >= 1 for p in self.pubs.values()), WAIT, proc), \
            "node did not subscribe"

    def send(self, topic: str, data) -> None:
        pub = self.pubs[topic]
        pub.publish(data)
        self.sent += 1
        assert pub.wait_for_all_acked(Duration(seconds=WAIT)), f"{topic}: not acknowledged"


def _health(probe: Probe, name: str) -> dict[str, str]:
    return probe.last_diag(name)


def _expect_rejection(probe: Probe, name: str, n: int, pattern: str, proc) -> None:
    """Wait until ``name`` reports ``rejected == n``; its ``last_rejection`` must match ``pattern``."""
    ok = probe.spin_until(lambda: int(_health(probe, name).get("rejected", -1)) >= n, WAIT, proc)
    h = _health(probe, name)
    assert ok and int(h["rejected"]) == n, (n, h)
    assert re.search(pattern, h["last_rejection"]), (pattern, h["last_rejection"])


@contextlib.contextmanager
def _running(context, node: str, *args: str, ros_args: tuple[str, ...] = ()):
    """``(process, probe)`` of a node started with ``args``; it must be alive at the end of the block
    and then stop cleanly on SIGTERM (exit 0, no traceback)."""
    proc = start_node(node, *args, ros_args=("-p", "diagnostics_period:=0.1", *ros_args))
    probe = Probe(context)
    try:
        yield proc, probe
        assert proc.poll() is None, f"{node} died"
    finally:
        probe.close()
        rc, out = stop(proc)
    assert rc == 0 and "Traceback" not in out, out


def _all_counted(probe: Probe, name: str, tx: _Sender, proc) -> dict[str, str]:
    """Wait until the node has counted every message sent; returns its last diagnostics."""
    probe.spin_until(lambda: int(_health(probe, name).get("received", -1)) >= tx.sent, WAIT, proc)
    h = _health(probe, name)
    assert int(h["received"]) == tx.sent, h
    return h


# --------------------------------------------------------------------------- predictor
@pytest.fixture(scope="module")
def bag_batches():
    return _bag_batches(6)


def test_predictor_rejects_bad_input_and_loses_no_valid_batch(rclpy_context, bag_batches):
    name, IB, BO = "/predictor", "/geocond/image_batch", "/geocond/backbone_output"
    with _running(rclpy_context, "predictor", "--refinement", "off", ros_args=("-p", "match_timeout:=1.0")) \
            as (proc, probe):
        probe.collect("/geocond/edges", EdgeReliabilityArray, output_qos(50))
        edges = probe.got["/geocond/edges"]
        tx = _Sender(probe, {IB: ImageBatch, BO: BackboneOutput}, proc)
        assert probe.spin_until(lambda: probe.node.count_publishers("/geocond/edges") >= 1, WAIT, proc)
        src = bag_batches[0]
        rejected = dropped = 0
        valid_ids: list[int] = []

        def valid(bid: int, pair: dict[str, bytes] | None = None) -> None:
            pair = pair or bag_batches[bid]
            tx.send(IB, pair["batch"])
            tx.send(BO, pair["output"])
            valid_ids.append(bid)
            assert probe.spin_until(lambda: any(m.batch_id == bid for m in edges), WAIT, proc), \
                f"no edges for valid batch {bid}; predictor: {_health(probe, name)}"

        def bad(msgs: list[tuple[str, bytes]], pattern: str) -> None:
            nonlocal rejected
            for topic, data in msgs:
                tx.send(topic, data)
            rejected += 1
            _expect_rejection(probe, name, rejected, pattern, proc)

        def pair(bid: int, edit_batch=None, edit_output=None) -> list[tuple[str, bytes]]:
            return [(IB, _renumbered(src["batch"], ImageBatch, bid, edit_batch)),
                    (BO, _renumbered(src["output"], BackboneOutput, bid, edit_output))]

        def nan_depth(m):
            d = m.depth[1].data
            d[0:4] = array.array("B", struct.pack("<f", math.nan))

        def wrong_s(m):
            m.frame_ids = array.array("Q", list(m.frame_ids)[:-1])

        def other_ids(m):
            m.frame_ids = array.array("Q", [f + 1000 for f in m.frame_ids])

        def bad_quat(m):
            m.cam_from_world[2].orientation.w *= 1.5

        def bad_encoding(m):
            m.images[0].encoding = "yuv422"

        valid(0)
        if platform.libc_ver()[0] == "glibc":  # retain_freed_memory (default true) applied, and said so
            probe.spin_until(lambda: "allocator" in _health(probe, name), WAIT, proc)  # the next diagnostics report
            assert _health(probe, name).get("allocator", "").startswith("glibc: mmap_threshold="), _health(probe, name)
        bad([(IB, GARBAGE)], r"^ImageBatch: undecodable CDR")
        valid(1)
        bad([(BO, GARBAGE[:40])], r"^BackboneOutput: undecodable CDR")
        bad(pair(100, edit_output=nan_depth), r"^BackboneOutput\.depth\[1\]\.data: 1 non-finite 32FC1 values")
        valid(2)
        bad(pair(101, edit_output=wrong_s), r"^BackboneOutput\.cam_from_world: length \d, expected \d \(S = \d\)")
        bad(pair(102, edit_output=other_ids), r"^BackboneOutput\.frame_ids: .* do not match ImageBatch\.frame_ids")
        valid(3)
        bad(pair(103, edit_output=bad_quat), r"^BackboneOutput\.cam_from_world\[2\]\.orientation: quaternion norm 1\.\d+ is not 1")
        bad(pair(104, edit_batch=bad_encoding), r"^ImageBatch\.images\[0\]\.encoding: 'yuv422' is not a colour encoding")
        valid(4)
        # batch halves whose ids never match: dropped (not rejected) after match_timeout
        tx.send(IB, pair(200)[0][1])
        tx.send(BO, pair(201)[1][1])
        dropped += 2
        assert probe.spin_until(lambda: int(_health(probe, name).get("dropped", -1)) >= dropped, WAIT, proc)
        h = _health(probe, name)
        assert int(h["dropped"]) == dropped and re.search(r"^batch 20[01]: no (ImageBatch|BackboneOutput) within 1\.0 s",
                                                            h["last_drop"]), h
        # a duplicate batch id is rejected; the batch itself is then completed and processed
        dup = pair(300)
        bad([dup[0], dup[0]], r"^ImageBatch\.batch_id: duplicate batch id 300")
        tx.send(BO, dup[1][1])
        valid_ids.append(300)
        assert probe.spin_until(lambda: any(m.batch_id == 300 for m in edges), WAIT, proc)
        valid(5)
        # every valid batch produced exactly one edge array of all S(S-1)/2 pairs; nothing else came out
        assert sorted(m.batch_id for m in edges) == sorted(valid_ids)
        assert all(len(m.edges) == 10 for m in edges)
        h = _all_counted(probe, name, tx, proc)
        assert int(h["rejected"]) == rejected and int(h["dropped"]) == dropped, h


def test_predictor_publishes_the_feed_forward_edges_when_bundle_adjustment_fails(rclpy_context, bag_batches):
    """refinement always: a batch whose images hold nothing to match (all black) still gets its edge array,
    nothing refined and the backbone's poses, and ``/diagnostics`` counts the failed refinement and names it;
    the batches around it are refined as usual."""
    name, IB, BO = "/predictor", "/geocond/image_batch", "/geocond/backbone_output"
    with _running(rclpy_context, "predictor", "--refinement", "always") as (proc, probe):
        probe.collect("/geocond/edges", EdgeReliabilityArray, output_qos(50))
        edges = probe.got["/geocond/edges"]
        tx = _Sender(probe, {IB: ImageBatch, BO: BackboneOutput}, proc)
        assert probe.spin_until(lambda: probe.node.count_publishers("/geocond/edges") >= 1, WAIT, proc)

        def black(m):
            for im in m.images:
                im.data = array.array("B", bytes(len(im.data)))

        def send(bid: int, edit_batch=None) -> EdgeReliabilityArray:
            src = bag_batches[1]
            tx.send(IB, _renumbered(src["batch"], ImageBatch, bid, edit_batch))
            tx.send(BO, _renumbered(src["output"], BackboneOutput, bid))
            assert probe.spin_until(lambda: any(m.batch_id == bid for m in edges), WAIT, proc), _health(probe, name)
            assert probe.spin_until(lambda: _health(probe, name).get("last_refinement", "").startswith(f"batch {bid}:"),
                                    WAIT, proc), _health(probe, name)
            return next(m for m in edges if m.batch_id == bid)

        before = send(400)
        assert any(e.refined for e in before.edges) and _health(probe, name)["refinement_failures"] == "0"
        failed = send(401, black)
        h = _health(probe, name)
        assert not any(e.refined for e in failed.edges) and len(failed.edges) == 10
        assert h["refinement_failures"] == "1" and h["last_refinement"].startswith("batch 401: 0 of 10 edges refined: "), h
        for a, b in zip(failed.edges, before.edges):  # the backbone's poses, as the batch before had them
            assert a.refined_j_from_i == a.ff_j_from_i and a.ff_j_from_i == b.ff_j_from_i
        after = send(402)
        assert any(e.refined for e in after.edges) and _health(probe, name)["refinement_failures"] == "1"


def test_predictor_survives_random_cdr_mutations(rclpy_context, bag_batches):
    """Seeded random damage to raw BackboneOutput CDR (byte flips in the structural head of the
    message, where lengths and shapes live, and truncations), each followed by a valid batch:
    whatever a mutant does (undecodable, invalid, or still valid), the node stays up, counts every
    message it received, and the next valid batch is answered."""
    name, IB, BO = "/predictor", "/geocond/image_batch", "/geocond/backbone_output"
    rng = np.random.default_rng(20261215)
    with _running(rclpy_context, "predictor", "--refinement", "off", ros_args=("-p", "match_timeout:=0.5")) \
            as (proc, probe):
        probe.collect("/geocond/edges", EdgeReliabilityArray, output_qos(50))
        edges = probe.got["/geocond/edges"]
        tx = _Sender(probe, {IB: ImageBatch, BO: BackboneOutput}, proc)
        src = bag_batches[0]
        for k in range(25):
            bid = 1000 + k
            mutant = bytearray(_renumbered(src["output"], BackboneOutput, bid))
            if k % 5 == 4:
                mutant = mutant[: int(rng.integers(8, len(mutant)))]
            else:
                for pos in rng.integers(4, 4096, size=int(rng.integers(1, 6))):
                    mutant[pos] = int(rng.integers(0, 256))
            tx.send(IB, _renumbered(src["batch"], ImageBatch, bid))
            tx.send(BO, bytes(mutant))
            good = 5000 + k
            tx.send(IB, _renumbered(src["batch"], ImageBatch, good))
            tx.send(BO, _renumbered(src["output"], BackboneOutput, good))
            assert probe.spin_until(lambda: any(m.batch_id == good for m in edges), WAIT, proc), \
                f"valid batch {good} after mutant {k} not answered; predictor: {_health(probe, name)}"
        assert int(_all_counted(probe, name, tx, proc)["rejected"]) > 0


# --------------------------------------------------------------------------- pose_graph
GT = np.concatenate([np.eye(3)[None], so3_exp(np.random.default_rng(5).normal(size=(9, 3)) * 0.6)])  # R_i, i = 0..9


def _edge(i: int, j: int, **fields) -> EdgeReliability:
    """A KEEP edge with the exact relative rotation R_ij = R_j R_i^T of the frames' GT rotations."""
    return keep_edge(i, j, GT[j % 10] @ GT[i % 10].T, 0.2, **fields)


def _array(batch_id: int, edges: list[EdgeReliability]) -> EdgeReliabilityArray:
    return EdgeReliabilityArray(batch_id=batch_id, model_id="test", failure_threshold_deg=30.0, edges=edges)


def _max_relative_error_deg(est: PoseGraphEstimate) -> float:
    """Largest error of the estimated relative rotations over all frame pairs (gauge-free)."""
    ids = list(est.frame_ids)
    Rw = np.stack([quat_to_matrix(np.array([q.x, q.y, q.z, q.w])) for q in est.world_from_camera])  # world_from_cam
    err = 0.0
    for a in range(len(ids)):
        for b in range(a + 1, len(ids)):
            R_est = Rw[b].T @ Rw[a]  # cam_b_from_cam_a = R_b R_a^T
            R_gt = GT[ids[b]] @ GT[ids[a]].T
            c = np.clip((np.trace(R_est.T @ R_gt) - 1) / 2, -1, 1)
            err = max(err, float(np.degrees(np.arccos(c))))
    return err


def test_pose_graph_rejects_bad_edges_and_keeps_every_valid_one(rclpy_context):
    name, topic = "/pose_graph", "/geocond/edges"
    with _running(rclpy_context, "pose_graph") as (proc, probe):
        probe.collect("/geocond/pose_graph", PoseGraphEstimate, output_qos(50))
        est = probe.got["/geocond/pose_graph"]
        tx = _Sender(probe, {topic: EdgeReliabilityArray}, proc)
        assert probe.spin_until(lambda: probe.node.count_publishers("/geocond/pose_graph") >= 1, WAIT, proc)
        rejected = 0
        valid_edges: set[tuple[int, int]] = set()

        def send(batch_id: int, edges: list[EdgeReliability], pattern: str | None = None) -> None:
            """Publish one array; its good edges must show up in the next estimate, a bad one be named."""
            nonlocal rejected
            n_before = len(est)
            tx.send(topic, _array(batch_id, edges))
            good = {(int(e.frame_i), int(e.frame_j)) for e in edges
                    if e.decision in (EdgeReliability.KEEP, EdgeReliability.REFINE) and (pattern is None or e is not edges[-1])}
            valid_edges.update(good)
            if pattern is not None:
                rejected += 1
                _expect_rejection(probe, name, rejected, pattern, proc)
            if valid_edges:
                assert probe.spin_until(lambda: len(est) > n_before, WAIT, proc), _health(probe, name)
                assert est[-1].edges_used == len(valid_edges), (est[-1].edges_used, valid_edges)

        # The node publishes only in reply to input, on a volatile topic: until its writer has matched
        # our reader (discovery runs each way on its own), a reply is lost. Resend the first array
        # (edges are keyed by pair, so a repeat changes nothing) until one reply arrives.
        for _ in range(12):
            n_first = len(est)
            tx.send(topic, _array(0, [_edge(0, 1), _edge(1, 2)]))
            if probe.spin_until(lambda: len(est) > n_first, 5.0, proc):
                break
        send(0, [_edge(0, 1), _edge(1, 2)])
        tx.send(topic, GARBAGE)
        rejected += 1
        _expect_rejection(probe, name, rejected, r"^EdgeReliabilityArray: undecodable CDR", proc)
        # the last edge of each array below is bad; the good ones before it must still enter the graph
        send(1, [_edge(2, 3), _edge(3, 4, uncertainty=math.nan)],
             r"^EdgeReliabilityArray\.edges\[1\]\.uncertainty: nan is not finite")
        bad_q = _edge(4, 5)
        bad_q.ff_j_from_i.rotation.w = 1.5
        send(2, [_edge(3, 5), bad_q], r"^EdgeReliabilityArray\.edges\[1\]\.ff_j_from_i\.rotation: quaternion norm")
        send(3, [_edge(4, 5), _edge(2**63, 5)], r"^EdgeReliabilityArray\.edges\[1\]\.frame_i: 9223372036854775808 "
                                                 r"outside the int64 range")
        send(4, [_edge(5, 6), _edge(6, 6)], r"^EdgeReliabilityArray\.edges\[1\]\.frame_j: edge joins frame 6 to itself")
        send(5, [_edge(6, 7), _edge(7, 8, weight=math.nan)],
             r"^EdgeReliabilityArray\.edges\[1\]\.weight: nan is not finite and > 0")
        send(6, [_edge(7, 8), _edge(8, 9, decision=9)],
             r"^EdgeReliabilityArray\.edges\[1\]\.decision: 9 is not KEEP/REFINE/PRUNE/REQUEST_VIEWS")
        send(7, [_edge(8, 9), _edge(0, 9)])
        # pruned edges are skipped, not rejected
        send(8, [_edge(1, 9, decision=EdgeReliability.PRUNE, weight=0.0)])
        last = est[-1]
        assert sorted(last.frame_ids) == list(range(10)) and last.edges_used == len(valid_edges) == 10
        assert _max_relative_error_deg(last) < 1e-4  # exact, consistent rotations: recovered exactly
        h = _all_counted(probe, name, tx, proc)
        assert int(h["rejected"]) == rejected and int(h["dropped"]) == 0, h
