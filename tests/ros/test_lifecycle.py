"""Managed (lifecycle) predictor, frontend and pose_graph (issue 18 item 4), over real DDS.

Each node runs as its own process started with ``--managed``; the test process drives it with an
independent rclpy client of the standard lifecycle services (``/<node>/change_state``,
``/<node>/get_state``, ``lifecycle_msgs``) and of ``/<node>/set_parameters``, feeds it through a
probe's publishers and reads its outputs and ``/diagnostics``:

* unconfigured, a node has no subscription and ignores input (nothing received, nothing out);
* configure with a corrupt checkpoint fails, names the file and why on ``/diagnostics``
  (``last_transition_error``, level ERROR), and the node stays unconfigured and running; after
  ``model`` is set to a valid checkpoint the same node configures;
* configure + activate -> edges for the bundled bag's (ImageBatch, BackboneOutput) pairs;
* deactivate right after a burst of pairs: every pair accepted before is published before the
  deactivate reply (nothing lost), nothing afterwards (no subscription, no output);
* reactivate works; cleanup frees the model (no publisher left, ``model_id`` empty), a second
  configure loads it again; shutdown exits 0;
* ``geocond launch --managed`` configures and activates the nodes before the player starts and
  reports a failed configure with the node and the reason (the node stays up, unconfigured).
"""

from __future__ import annotations

import contextlib
import os
import re
import time
from pathlib import Path
from typing import Any

import pytest
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor

from node_harness import Probe, keep_edge, start_node, stop

from geocond_ros.qos import output_qos
from msg_defs.msg import (BackboneOutput, EdgeReliabilityArray, ImageBatch,
                          PoseGraphEstimate)

ROOT = Path(__file__).resolve().parents[2]
WAIT = 60.0  # generous: every wait ends as soon as its condition holds
IB, BO, EDGES = "/geocond/image_batch", "/geocond/backbone_output", "/geocond/edges"


class Lifecycle:
    """The test's own client of one node's lifecycle and parameter services."""

    def __init__(self, probe: Probe, node: str, proc: Any) -> None:
        from lifecycle_msgs.srv import ChangeState, GetState
        from rcl_interfaces.srv import SetParameters

        self.probe, self.proc, self.node = probe, proc, node
        self.change = probe.node.create_client(ChangeState, f"/{node}/change_state")
        self.get = probe.node.create_client(GetState, f"/{node}/get_state")
        self.setp = probe.node.create_client(SetParameters, f"/{node}/set_parameters")
        for c in (self.change, self.get, self.setp):
            assert probe.spin_until(c.service_is_ready, WAIT, proc), f"{c.srv_name}: no service"

    def _call(self, client: Any, request: Any) -> Any:
        future = client.call_async(request)
        assert self.probe.spin_until(future.done, WAIT, self.proc), f"{client.srv_name}: no reply"
        return future.result()

    def state(self) -> str:
        from lifecycle_msgs.srv import GetState

        return self._call(self.get, GetState.Request()).current_state.label

    def transition(self, label: str) -> bool:
        from lifecycle_msgs.msg import Transition
        from lifecycle_msgs.srv import ChangeState

        return bool(self._call(self.change, ChangeState.Request(transition=Transition(label=label))).success)

    def set_parameter(self, name: str, value: str) -> None:
        from rclpy.parameter import Parameter
        from rcl_interfaces.srv import SetParameters

        res = self._call(self.setp, SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()]))
        assert res.results[0].successful, res.results[0].reason


@contextlib.contextmanager
def _managed(context: Any, node: str, *args: str, flag: bool = True, autostart: bool = False):
    """``(process, probe, lifecycle client)`` of ``node --managed ARGS`` (``flag=False``: ``-p managed:=true``
    instead; ``autostart``: ``-p autostart:=true``); it must be alive at the end of the block and exit 0 (no
    traceback) after the shutdown transition."""
    ros = ("-p", "diagnostics_period:=0.1") + (() if flag else ("-p", "managed:=true")) \
        + (("-p", "autostart:=true") if autostart else ())
    proc = start_node(node, *(("--managed",) if flag else ()), *args, ros_args=ros)
    probe = Probe(context)
    try:
        lc = Lifecycle(probe, node, proc)
        yield proc, probe, lc
        assert proc.poll() is None, f"{node} died"
        assert lc.transition("shutdown")
        proc.wait(timeout=WAIT)
    finally:
        probe.close()
        rc, out = stop(proc)
    assert rc == 0 and "Traceback" not in out, out


def _diag(probe: Probe, node: str) -> dict[str, str]:
    return probe.last_diag(f"/{node}")


def _wait_diag(probe: Probe, node: str, key: str, value: str, proc: Any) -> dict[str, str]:
    assert probe.spin_until(lambda: _diag(probe, node).get(key) == value, WAIT, proc), (key, value, _diag(probe, node))
    return _diag(probe, node)


class _Sender:
    def __init__(self, probe: Probe, topics: dict[str, type]) -> None:
        self.pubs = {t: probe.node.create_publisher(cls, t, output_qos(50)) for t, cls in topics.items()}

    def subscribed(self, probe: Probe, proc: Any, n: int = 1) -> bool:
        return probe.spin_until(lambda: all(p.get_subscription_count() >= n for p in self.pubs.values()), WAIT, proc)

    def send(self, topic: str, data: Any) -> None:
        self.pubs[topic].publish(data)
        assert self.pubs[topic].wait_for_all_acked(Duration(seconds=WAIT)), f"{topic}: not acknowledged"


@pytest.fixture(scope="module")
def pairs() -> dict[int, dict[str, bytes]]:
    from test_node_robustness import _bag_batches

    return _bag_batches(5)


def test_managed_predictor_lifecycle(rclpy_context, pairs, tmp_path):
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint, truncated")
    ids = sorted(pairs)
    with _managed(rclpy_context, "predictor", "--refinement", "off", "--model", str(corrupt)) as (proc, probe, lc):
        probe.collect(EDGES, EdgeReliabilityArray, output_qos(50))
        edges = probe.got[EDGES]
        tx = _Sender(probe, {IB: ImageBatch, BO: BackboneOutput})

        # unconfigured: no subscription, input ignored
        assert lc.state() == "unconfigured"
        _wait_diag(probe, "predictor", "lifecycle_state", "unconfigured", proc)
        assert probe.node.count_subscribers(IB) == 0 and probe.node.count_publishers(EDGES) == 0
        tx.pubs[IB].publish(pairs[ids[0]]["batch"])
        tx.pubs[BO].publish(pairs[ids[0]]["output"])
        probe.spin_for(1.0)
        assert not edges and _diag(probe, "predictor").get("received") == "0"

        # a corrupt checkpoint: the transition fails with the reason, the node stays unconfigured and up
        assert not lc.transition("configure")
        h = _wait_diag(probe, "predictor", "lifecycle_state", "unconfigured", proc)
        assert h["_level"] == "2" and "corrupt.pt" in h["last_transition_error"] \
            and "not a readable GeoCond checkpoint" in h["last_transition_error"], h
        assert proc.poll() is None and lc.state() == "unconfigured"

        # a valid model set while unconfigured; configure loads it, activate subscribes
        from geocond_ros.nodes.predictor import DEFAULT_MODEL

        lc.set_parameter("model", DEFAULT_MODEL)
        assert lc.transition("configure") and lc.state() == "inactive"
        assert _diag(probe, "predictor").get("model_id"), "no model after configure"
        assert probe.node.count_subscribers(IB) == 0, "inactive but subscribed"
        assert lc.transition("activate") and lc.state() == "active"
        assert tx.subscribed(probe, proc)
        tx.send(IB, pairs[ids[0]]["batch"])
        tx.send(BO, pairs[ids[0]]["output"])
        assert probe.spin_until(lambda: any(m.batch_id == ids[0] for m in edges), WAIT, proc), _diag(probe, "predictor")

        # a burst, then deactivate at once: every accepted pair is published before the reply
        for bid in ids[1:4]:
            tx.send(IB, pairs[bid]["batch"])
            tx.send(BO, pairs[bid]["output"])
        assert probe.spin_until(lambda: int(_diag(probe, "predictor").get("received", 0)) >= 8, WAIT, proc)
        assert lc.transition("deactivate") and lc.state() == "inactive"
        assert probe.spin_until(lambda: {m.batch_id for m in edges} >= set(ids[:4]), 10.0, proc), \
            f"accepted work lost at deactivate: {sorted(m.batch_id for m in edges)}"
        # inactive: no subscription, nothing new comes out
        assert probe.spin_until(lambda: probe.node.count_subscribers(IB) == 0, WAIT, proc)
        n = len(edges)
        tx.pubs[IB].publish(pairs[ids[4]]["batch"])
        tx.pubs[BO].publish(pairs[ids[4]]["output"])
        probe.spin_for(1.5)
        assert len(edges) == n and int(_diag(probe, "predictor")["received"]) == 8

        # reactivate: works again
        assert lc.transition("activate")
        assert tx.subscribed(probe, proc)
        tx.send(IB, pairs[ids[4]]["batch"])
        tx.send(BO, pairs[ids[4]]["output"])
        assert probe.spin_until(lambda: any(m.batch_id == ids[4] for m in edges), WAIT, proc)

        # cleanup frees the model, the publishers and half-matched batches (counted); configure loads it again
        from test_node_robustness import _renumbered

        tx.send(IB, _renumbered(pairs[ids[0]]["batch"], ImageBatch, 999))
        assert probe.spin_until(lambda: int(_diag(probe, "predictor")["received"]) == 11, WAIT, proc)
        assert lc.transition("deactivate") and lc.transition("cleanup") and lc.state() == "unconfigured"
        h = _wait_diag(probe, "predictor", "lifecycle_state", "unconfigured", proc)
        assert h.get("model_id") == "" and h["dropped"] == "1" and "batch 999: cleaned up" in h["last_drop"], h
        assert probe.spin_until(lambda: probe.node.count_publishers(EDGES) == 0, WAIT, proc)
        assert lc.transition("configure")
        assert _wait_diag(probe, "predictor", "lifecycle_state", "inactive", proc).get("model_id")
        assert len({m.batch_id for m in edges}) == 5 and len(edges) == 5  # each batch once


def test_autostart_predictor_configures_and_activates_itself(rclpy_context, pairs, tmp_path):
    """``-p autostart:=true`` (what the launch files' ``managed:=true`` sets): no transition is sent, the
    node is active and publishes edges, and its lifecycle services serve later transitions; with a
    corrupt checkpoint it stays unconfigured and up, the reason on /diagnostics."""
    ids = sorted(pairs)
    with _managed(rclpy_context, "predictor", "--refinement", "off", autostart=True) as (proc, probe, lc):
        probe.collect(EDGES, EdgeReliabilityArray, output_qos(50))
        edges = probe.got[EDGES]
        tx = _Sender(probe, {IB: ImageBatch, BO: BackboneOutput})
        assert lc.state() == "active"
        _wait_diag(probe, "predictor", "lifecycle_state", "active", proc)
        assert tx.subscribed(probe, proc)
        tx.send(IB, pairs[ids[0]]["batch"])
        tx.send(BO, pairs[ids[0]]["output"])
        assert probe.spin_until(lambda: any(m.batch_id == ids[0] for m in edges), WAIT, proc), _diag(probe, "predictor")
        assert lc.transition("deactivate") and lc.state() == "inactive"
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint")
    with _managed(rclpy_context, "predictor", "--model", str(corrupt), autostart=True) as (proc, probe, lc):
        h = _wait_diag(probe, "predictor", "lifecycle_state", "unconfigured", proc)
        assert h["_level"] == "2" and "corrupt.pt" in h.get("last_transition_error", ""), h
        assert lc.state() == "unconfigured" and probe.node.count_subscribers(IB) == 0


def test_managed_frontend_lifecycle(rclpy_context, pairs):
    ids = sorted(pairs)[:3]
    with _managed(rclpy_context, "frontend", "--backbone", "vggt") as (proc, probe, lc):
        probe.collect(BO, BackboneOutput, output_qos(50))
        outs = probe.got[BO]
        tx = _Sender(probe, {IB: ImageBatch})
        # a learned backbone without weights: fails with the reason, stays unconfigured
        assert not lc.transition("configure")
        h = _wait_diag(probe, "frontend", "lifecycle_state", "unconfigured", proc)
        assert "weights" in h["last_transition_error"], h
        lc.set_parameter("backbone", "classical")
        assert lc.transition("configure") and lc.transition("activate")
        assert tx.subscribed(probe, proc)
        for bid in ids:  # the backbone takes a while per batch: the later ones wait in the queue
            tx.send(IB, pairs[bid]["batch"])
        assert probe.spin_until(lambda: int(_diag(probe, "frontend").get("received", 0)) >= len(ids), WAIT, proc)
        assert lc.transition("deactivate")
        assert probe.spin_until(lambda: {m.batch_id for m in outs} >= set(ids), 10.0, proc), \
            f"accepted batches lost at deactivate: {sorted(m.batch_id for m in outs)}"
        assert lc.transition("activate") and tx.subscribed(probe, proc)
        assert lc.transition("deactivate") and lc.transition("cleanup") and lc.state() == "unconfigured"
        assert probe.spin_until(lambda: probe.node.count_publishers(BO) == 0, WAIT, proc)


def test_managed_pose_graph_lifecycle(rclpy_context):
    import numpy as np

    from geocond_core.geometry import so3_exp

    with _managed(rclpy_context, "pose_graph", flag=False) as (proc, probe, lc):  # the parameter, not the flag
        probe.collect("/geocond/pose_graph", PoseGraphEstimate, output_qos(50))
        est = probe.got["/geocond/pose_graph"]
        tx = _Sender(probe, {EDGES: EdgeReliabilityArray})
        assert probe.node.count_subscribers(EDGES) == 0
        assert lc.transition("configure") and lc.transition("activate")
        assert tx.subscribed(probe, proc)
        for b in range(3):
            arr = EdgeReliabilityArray(batch_id=b)
            arr.edges = [keep_edge(b, b + 1, so3_exp(np.array([0.0, 0.1, 0.0])), 0.2)]
            tx.send(EDGES, arr)
        assert lc.transition("deactivate")  # the estimate of every array received is out first
        assert probe.spin_until(lambda: bool(est) and len(est[-1].frame_ids) == 4, 10.0, proc), \
            [list(e.frame_ids) for e in est]
        assert lc.transition("cleanup") and lc.state() == "unconfigured"


# --------------------------------------------------------------------------- geocond launch --managed
@pytest.fixture(scope="module")
def two_pair_bag(pairs, tmp_path_factory) -> Path:
    """The bundled bag's first two (ImageBatch, BackboneOutput) pairs as a bag of their own."""
    from geocond_ros.bag import BagWriter

    out = tmp_path_factory.mktemp("bags") / "two"
    with BagWriter(out) as bag:
        bag.add_topic(IB, "msg_defs/msg/ImageBatch")
        bag.add_topic(BO, "msg_defs/msg/BackboneOutput")
        for k, bid in enumerate(sorted(pairs)[:2]):
            t = 1_700_000_000_000_000_000 + k * 200_000_000
            bag.write(IB, t, pairs[bid]["batch"])
            bag.write(BO, t + 1, pairs[bid]["output"])
    return out


def test_geocond_launch_managed_configures_and_activates(ros_domain, two_pair_bag, tmp_path):
    from test_supervisor import _Run

    run = _Run("--managed", "--bag", str(two_pair_bag), "--exit-when-done", "--rate", "0",
               "--log-dir", str(tmp_path / "logs"), "--drain-quiet", "1.5")
    rc = run.finish(timeout=120)
    assert rc == 0, run.text
    for name in ("predictor", "pose_graph"):
        assert f"{name} configured and active (managed)" in run.text and f"{name} stopped (exit 0)" in run.text
        assert re.search(rf"started {name} \(pid \d+\): .*--managed", run.text), run.text
    assert run.text.index("configured and active") < run.text.index("started bag_player")
    assert "bag_player finished (exit 0)" in run.text and "graph stopped (clean)" in run.text
    log = (tmp_path / "logs" / "pose_graph.log").read_text()
    assert "ready, managed" in log


def test_geocond_launch_managed_reports_a_failed_configure(ros_domain, tmp_path):
    import signal

    import yaml

    from geocond_ros.supervisor import DEFAULT_CONFIG
    from test_supervisor import _Run

    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"\x00" * 64)
    cfg = yaml.safe_load(DEFAULT_CONFIG.read_text())
    cfg["predictor"]["ros__parameters"]["model"] = str(corrupt)
    config = tmp_path / "geocond.yaml"
    config.write_text(yaml.safe_dump(cfg))
    run = _Run("--managed", "--no-frontend", "--config", str(config), "--log-dir", str(tmp_path / "logs"))
    try:
        m = run.wait_for(r"predictor: configure failed: (.*); it stays unconfigured \(pid (\d+)\)", 60)
        assert "corrupt.pt" in m.group(1) and "not a readable GeoCond checkpoint" in m.group(1), m.group(0)
        run.wait_for(r"pose_graph configured and active \(managed\)", 60)
        time.sleep(1.0)
        os.kill(int(m.group(2)), 0)  # the unconfigured predictor is still running
    finally:
        run.proc.send_signal(signal.SIGTERM)
    rc = run.finish(timeout=60)
    assert rc == 1 and "failed: ['predictor']" in run.text, run.text
    assert "predictor stopped (exit 0)" in run.text and "pose_graph stopped (exit 0)" in run.text
