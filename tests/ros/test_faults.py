"""Faults (issue 9): a corrupt or mismatched checkpoint refused at predictor start-up (exit 2, a
message naming why); the pose_graph node SIGKILLed mid-run and restarted on its journal restores
every accepted edge (a torn last line included).

Covered beside their twins elsewhere: truncated bags and a bag with a corrupt record through the
player, a recorder stopped by SIGTERM (``tests/ros/test_bag.py``), the supervisor restarting a
SIGKILLed node (``tests/ros/test_supervisor.py``).
"""

from __future__ import annotations

import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from node_harness import Probe, keep_edge, start_node, stop

from geocond_core.learn.head import load_checkpoint, save_checkpoint
from geocond_ros.nodes import predictor
from geocond_ros.nodes.predictor import DEFAULT_MODEL

ROOT = Path(__file__).resolve().parents[2]
WAIT = 60.0


# --------------------------------------------------------------------------- checkpoints
def _bad_checkpoints(tmp: Path) -> dict[str, tuple[Path, str]]:
    """name -> (file, pattern of the predictor's refusal)."""
    good = Path(DEFAULT_MODEL).read_bytes()
    (tmp / "truncated.pt").write_bytes(good[: len(good) // 3])
    (tmp / "garbage.pt").write_bytes(bytes(range(256)) * 40)
    (tmp / "empty.pt").write_bytes(b"")
    model = load_checkpoint(DEFAULT_MODEL)
    model.feature_names = tuple(reversed(model.feature_names))
    save_checkpoint(model, tmp / "reordered.pt")
    payload = torch.load(DEFAULT_MODEL, map_location="cpu", weights_only=True)
    torch.save({**payload, "format_version": 99}, tmp / "future.pt")
    torch.save({**payload, "format": "someone-elses-head"}, tmp / "foreign.pt")
    sd = dict(payload["state_dict"])
    sd["u.weight"] = torch.zeros(1, 7)
    torch.save({**payload, "state_dict": sd}, tmp / "wrong_shapes.pt")
    (tmp / "model.onnx").write_bytes(good)
    return {
        "truncated": (tmp / "truncated.pt", r"not a readable GeoCond checkpoint"),
        "garbage": (tmp / "garbage.pt", r"not a readable GeoCond checkpoint"),
        "empty": (tmp / "empty.pt", r"not a readable GeoCond checkpoint"),
        "reordered": (tmp / "reordered.pt", r"feature order \['native_conf', .* does not match the expected "
                                            r"\['parallax', "),
        "future": (tmp / "future.pt", r"checkpoint format version 99 is not supported"),
        "foreign": (tmp / "foreign.pt", r"not a GeoCond head checkpoint \(format 'someone-elses-head'\)"),
        "wrong_shapes": (tmp / "wrong_shapes.pt", r"weights do not fit the head architecture"),
        "not_pt": (tmp / "model.onnx", r"model: '.*model\.onnx' is not a \.pt checkpoint file"),
        "missing": (tmp / "missing.pt", r"model: checkpoint '.*missing\.pt' does not exist"),
        "url": (Path("https://example.com/head.pt"), r"model: 'https://example\.com/head\.pt' is a URL; only local "
                                                     r"checkpoint files are loaded"),
        "directory": (tmp, r"is not a \.pt checkpoint file"),
    }


def test_predictor_refuses_a_corrupt_checkpoint_at_start_up_with_exit_2(ros_domain, tmp_path):
    """The real process: exit status 2, one clear line on stderr, no traceback, nothing served."""
    path, pattern = _bad_checkpoints(tmp_path)["truncated"]
    r = subprocess.run([sys.executable, "-m", "geocond_ros.nodes.predictor", "--model", str(path)], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert re.search(rf"^predictor: error: {re.escape(str(path))}: {pattern}", r.stderr, re.M), r.stderr
    assert "Traceback" not in r.stderr and "ready" not in r.stdout


@pytest.mark.parametrize("case", ["garbage", "empty", "reordered", "future", "foreign", "wrong_shapes", "not_pt",
                                  "missing", "url", "directory"])
def test_predictor_refuses_every_bad_or_mismatched_checkpoint(ros_domain, tmp_path, capsys, case):
    """The same entry point in-process (``main`` returns the exit status) for every kind of bad file."""
    path, pattern = _bad_checkpoints(tmp_path)[case]
    model = "https://example.com/head.pt" if case == "url" else str(path)
    assert predictor.main(["--model", model]) == 2
    err = capsys.readouterr()
    assert re.search(r"^predictor: error: .*" + pattern, err.err, re.M), err.err
    assert "ready" not in err.out


def test_predictor_starts_with_the_shipped_checkpoint_parameter_validation(tmp_path):
    """validated_model_path: the shipped checkpoint passes; the checks run before anything is loaded."""
    from geocond_ros.nodes.predictor import validated_model_path

    assert validated_model_path(DEFAULT_MODEL) == Path(DEFAULT_MODEL)
    shutil.copy(DEFAULT_MODEL, tmp_path / "copy.pt")
    assert validated_model_path(str(tmp_path / "copy.pt")) == tmp_path / "copy.pt"
    for bad in ("file:///etc/passwd.pt", "s3://bucket/head.pt", "http://robot/head.pt"):
        with pytest.raises(ValueError, match=r"is a URL; only local checkpoint files are loaded"):
            validated_model_path(bad)


# --------------------------------------------------------------------------- pose-graph journal
def _edges_array(batch_id: int, pairs: list[tuple[int, int, float]]):
    """Edge array with exact relative rotations of fixed random camera rotations; ``u`` per edge."""
    from geocond_core.geometry import so3_exp
    from msg_defs.msg import EdgeReliabilityArray

    R = so3_exp(np.random.default_rng(11).normal(size=(12, 3)) * 0.7)
    return EdgeReliabilityArray(batch_id=batch_id, model_id="test", failure_threshold_deg=30.0,
                                edges=[keep_edge(i, j, R[j] @ R[i].T, u) for i, j, u in pairs])


def _estimate_after(probe: Probe, pub, msg, est: list, proc):
    from rclpy.duration import Duration

    n = len(est)
    pub.publish(msg)
    assert pub.wait_for_all_acked(Duration(seconds=WAIT))
    assert probe.spin_until(lambda: len(est) > n, WAIT, proc), "no estimate"
    return est[-1]


def _summary(e) -> tuple:
    return (list(e.frame_ids), int(e.edges_used), int(e.edges_pruned),
            np.round([[q.x, q.y, q.z, q.w] for q in e.world_from_camera], 9).tolist())


class _Side:
    """A probe on its own DDS participant: a publisher on /geocond/edges, the estimates collected."""

    def __init__(self, context) -> None:
        from geocond_ros.qos import output_qos
        from msg_defs.msg import EdgeReliabilityArray, PoseGraphEstimate

        self.probe = Probe(context)
        self.probe.collect("/geocond/pose_graph", PoseGraphEstimate, output_qos(50))
        self.est = self.probe.got["/geocond/pose_graph"]
        self.pub = self.probe.node.create_publisher(EdgeReliabilityArray, "/geocond/edges", output_qos(10))

    def estimate_after(self, msg, proc):
        return _estimate_after(self.probe, self.pub, msg, self.est, proc)


def test_pose_graph_killed_with_sigkill_restores_every_accepted_edge_from_its_journal(rclpy_context, ros_domain,
                                                                                      tmp_path):
    import rclpy
    from rclpy.context import Context

    journal = tmp_path / "pg.journal.jsonl"
    side = _Side(rclpy_context)
    procs, ctx2, side2 = [], None, None
    try:
        proc = start_node("pose_graph", "--journal", str(journal), ros_args=("-p", "diagnostics_period:=0.1"))
        procs.append(proc)
        assert side.probe.spin_until(lambda: side.pub.get_subscription_count() >= 1, WAIT, proc)
        side.estimate_after(_edges_array(0, [(0, 1, 0.5), (1, 2, 0.4), (2, 3, 0.3)]), proc)
        side.estimate_after(_edges_array(1, [(3, 4, 0.2), (1, 2, 0.1), (0, 1, 0.9)]), proc)  # 1-2 improved
        before = side.estimate_after(_edges_array(2, [(4, 5, 0.2), (5, 6, 0.3), (0, 6, 0.6)]), proc)
        assert before.edges_used == 7 and list(before.frame_ids) == list(range(7))
        lines = journal.read_text().splitlines()
        assert len(lines) == 8  # every accepted edge and the improvement; the worse (0, 1) was not accepted
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=20) == -signal.SIGKILL
        side.probe.close()  # a fresh participant: the old one would wait out the dead reader's lease on every ack
        ctx2 = Context()
        rclpy.init(context=ctx2, domain_id=ros_domain)
        side2 = _Side(ctx2)
        with journal.open("a") as f:  # what a kill in the middle of a write leaves behind
            f.write('{"i": 7, "j": 8, "u": 0.1, "w": 0.9, "R": [1.0, 0.0')
        proc = start_node("pose_graph", "--journal", str(journal), ros_args=("-p", "diagnostics_period:=0.1"))
        procs.append(proc)
        probe = side2.probe
        assert probe.spin_until(lambda: side2.pub.get_subscription_count() >= 1, WAIT, proc)
        assert probe.spin_until(lambda: probe.last_diag("/pose_graph").get("restored_edges") == "8", WAIT, proc), \
            probe.last_diag("/pose_graph")
        h = probe.last_diag("/pose_graph")
        assert h["rejected"] == "1" and re.search(r"journal .*pg\.journal\.jsonl: line 9 unreadable", h["last_rejection"])
        # an array of pruned edges adds nothing but makes the node publish its (restored) estimate
        pruned = _edges_array(3, [(8, 9, 3.0)])
        pruned.edges[0].decision, pruned.edges[0].weight = pruned.edges[0].PRUNE, 0.0
        after = side2.estimate_after(pruned, proc)
        assert _summary(after) == _summary(before)
        # the restarted node goes on from there
        more = side2.estimate_after(_edges_array(4, [(6, 7, 0.2)]), proc)
        assert more.edges_used == 8 and list(more.frame_ids) == list(range(8))
        rc, out = stop(proc)
        assert rc == 0 and "restored 8 edges from" in out, out
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        if side2 is not None:
            side2.probe.close()
        if ctx2 is not None:
            ctx2.try_shutdown()
