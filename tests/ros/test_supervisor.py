"""supervisor / geocond launch: the graph description, the config file in every node, and the
supervised graph of real node processes over DDS (restart after SIGKILL, SIGTERM forwarding,
--exit-when-done on a bag with recording)."""

from __future__ import annotations

import math
import os
import py_compile
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from geocond_ros.supervisor import DEFAULT_CONFIG, RECORD_TOPICS, NodeSpec, build_graph, ros_value

ROOT = Path(__file__).resolve().parents[2]
NODES = ("batcher", "frontend", "predictor", "pose_graph", "bag_player", "recorder", "assessor")


# --------------------------------------------------------------------------- the graph description
def test_graph_modes():
    def names(specs):
        return [s.name for s in specs]

    batches_and_outputs = {"/geocond/image_batch": "msg_defs/msg/ImageBatch",
                           "/geocond/backbone_output": "msg_defs/msg/BackboneOutput",
                           "/geocond/ground_truth": "msg_defs/msg/FramePoses"}
    assert names(build_graph()) == ["batcher", "frontend", "predictor", "pose_graph"]
    assert names(build_graph(frontend=False)) == ["batcher", "predictor", "pose_graph"]
    assert names(build_graph(assessor=True)) == ["batcher", "frontend", "predictor", "assessor", "pose_graph"]
    for autostart in (False, True):  # geocond launch --managed drives them; the launch files' managed:=true autostarts
        managed = {s.name: s for s in build_graph(managed=True, autostart=autostart)}
        assert {n for n, s in managed.items() if s.managed} == {"frontend", "predictor", "pose_graph"}
        cmd = managed["predictor"].command(None)
        assert "--managed" in cmd and f"predictor:autostart:={'true' if autostart else 'false'}" in cmd
        assert managed["batcher"].params == () and "--managed" not in managed["batcher"].command(None)
    g = build_graph("B", bag_topics=batches_and_outputs, record="OUT", rate=2.0)
    assert names(g) == ["predictor", "pose_graph", "recorder", "bag_player"]
    player, recorder = g[-1], g[-2]
    assert player.oneshot and not player.restart and player.start_after_ready
    assert player.argv() == ["--bag", "B", "--wait-for-subscribers", "1", "--wait-topics", "/geocond/image_batch",
                             "/geocond/backbone_output", "--rate", "2.0"]
    assert recorder.stop_last and recorder.argv() == ["--output", "OUT", "--topic", *RECORD_TOPICS]
    assert recorder.argv(2)[:2] == ["--output", "OUT.restart2"]
    only_batches = {"/geocond/image_batch": "msg_defs/msg/ImageBatch"}
    assert names(build_graph("B", bag_topics=only_batches)) == ["frontend", "predictor", "pose_graph", "bag_player"]
    camera = {"/cam/image": "sensor_msgs/msg/Image", "/cam/info": "sensor_msgs/msg/CameraInfo"}
    g = build_graph("B", bag_topics=camera)
    assert names(g) == ["batcher", "frontend", "predictor", "pose_graph", "bag_player"]
    assert g[0].argv() == ["--image-topic", "/cam/image", "--camera-info-topic", "/cam/info"]
    assert g[0].params == (("input_reliable", True),)
    assert g[-1].argv()[-1] == "/cam/image"  # the player waits for the batcher's subscription
    with pytest.raises(ValueError, match="no /geocond/image_batch"):
        build_graph("B", bag_topics={"/x": "std_msgs/msg/String"})
    with pytest.raises(ValueError, match="several image topics"):
        build_graph("B", bag_topics={"/a": "sensor_msgs/msg/Image", "/b": "sensor_msgs/msg/Image"})


def test_node_command_and_parameter_values():
    spec = NodeSpec("batcher", ("--stride", "3"), params=(("input_reliable", True), ("frame_id", "123"),
                                                           ("min_motion", 2.0), ("exclude", ["/a", "/b"])))
    assert spec.command("C.yaml", python="py") == [
        "py", "-u", "-m", "geocond_ros.nodes.batcher", "--stride", "3", "--ros-args", "--params-file", "C.yaml",
        "-p", "batcher:input_reliable:=true", "-p", 'batcher:frame_id:="123"', "-p", "batcher:min_motion:=2.0",
        "-p", 'batcher:exclude:=["/a", "/b"]']
    assert ros_value(math.inf) == ".inf" and ros_value(3) == "3"
    assert NodeSpec("predictor").command(None, python="py") == ["py", "-u", "-m", "geocond_ros.nodes.predictor"]


def test_launcher_overrides_win_over_the_params_file():
    """A value the params file sets (pose_graph.window: 0) is overridden by the launcher's -p."""
    from geocond_ros.nodes import init_context
    from geocond_ros.nodes.pose_graph import _node_class

    ctx = init_context("pose_graph", NodeSpec("pose_graph", params=(("window", 200),)).ros_args(DEFAULT_CONFIG))
    try:
        node = _node_class()(ctx, [], None)
        assert node.params["window"] == 200
        node.executor_.shutdown()
        node.destroy_node()
    finally:
        ctx.try_shutdown()


def test_launch_files_compile_and_use_the_shared_graph():
    for name in ("geocond.launch.py", "geocond_bag.launch.py"):
        path = ROOT / "launch" / name
        py_compile.compile(str(path), doraise=True)
        text = path.read_text()
        assert "build_graph(" in text and "to_launch_nodes(" in text and "generate_launch_description" in text
        assert 'assessor=_truthy(value("assessor"))' in text and 'DeclareLaunchArgument("assessor"' in text
        assert 'managed=_truthy(value("managed")), autostart=True' in text and 'DeclareLaunchArgument("managed"' in text


# --------------------------------------------------------------------------- config/geocond.yaml in each node
def _perturbed(value):
    """A different value of the same type that every node still accepts."""
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return value + 1
    if isinstance(value, float):
        return value if math.isinf(value) else value + 0.25
    if isinstance(value, str) and value.startswith("/"):
        return value + "_t"
    return value


def _construct_all(config: Path) -> dict[str, dict]:
    import importlib

    from geocond_ros.nodes import init_context

    got = {}
    for name in NODES:
        mod = importlib.import_module(f"geocond_ros.nodes.{name}")
        ctx = init_context(name, ["--params-file", str(config)])
        node = None
        try:
            node = mod._node_class()(ctx)
            got[name] = dict(node.params)
        finally:
            if node is not None:
                node.executor_.shutdown()
                node.destroy_node()
            ctx.try_shutdown()
    return got


def test_config_yaml_loads_in_each_node(ros_domain, tmp_path):
    import importlib

    doc = yaml.safe_load(DEFAULT_CONFIG.read_text())
    assert set(doc) == {"/**", *NODES}
    common = doc["/**"]["ros__parameters"]
    for name in NODES:
        section = doc[name]["ros__parameters"]
        table = importlib.import_module(f"geocond_ros.nodes.{name}").PARAMETERS
        assert set(section) <= set(table), (name, set(section) - set(table))
        assert set(common) <= set(table)
        for k, v in section.items():  # the shipped values are the declared defaults
            assert v == table[k][0], (name, k)
    # every value changed: the nodes must take the file's values, per node section and /**
    changed = {sec: {"ros__parameters": {k: _perturbed(v) for k, v in body["ros__parameters"].items()}}
               for sec, body in doc.items()}
    path = tmp_path / "changed.yaml"
    path.write_text(yaml.safe_dump(changed))
    params = _construct_all(path)
    n_changed = 0
    for name in NODES:
        expected = {**changed["/**"]["ros__parameters"], **changed[name]["ros__parameters"]}
        for k, v in expected.items():
            assert params[name][k] == v, (name, k, params[name][k], v)
            n_changed += v != doc.get(name, {}).get("ros__parameters", {}).get(k, common.get(k))
    assert n_changed > 60


# --------------------------------------------------------------------------- the supervised graph
class _Run:
    """``python -m geocond_ros.supervisor ARGS`` with its output collected line by line."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen([sys.executable, "-u", "-m", "geocond_ros.supervisor", *args], cwd=ROOT,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    @property
    def text(self) -> str:
        return "\n".join(self.lines)

    def wait_for(self, pattern: str, timeout: float, start: int = 0) -> re.Match:
        deadline = time.monotonic() + timeout
        rx = re.compile(pattern)
        while time.monotonic() < deadline:
            for line in self.lines[start:]:
                m = rx.search(line)
                if m:
                    return m
            if self.proc.poll() is not None and not self._t.is_alive():
                break
            time.sleep(0.05)
        raise AssertionError(f"{pattern!r} not seen within {timeout} s; output:\n{self.text}")

    def finish(self, timeout: float) -> int:
        try:
            rc = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(f"supervisor did not exit within {timeout} s; output:\n{self.text}") from None
        self._t.join(timeout=5)
        return rc


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory):
    """Two batches of three rendered 320x240 frames with precomputed classical outputs."""
    from geocond_core.backbones.classical import ClassicalBackbone
    from geocond_core.data.synth import render_scene
    from geocond_ros.bag import BagWriter
    from geocond_ros.conversions import make_header, make_image_batch, prediction_to_backbone_output
    from geocond_ros.typestore import canonical_cdr

    out = tmp_path_factory.mktemp("bags") / "small"
    seq = render_scene("indoor", 5, "forward", 4)
    backbone = ClassicalBackbone()
    with BagWriter(out) as bag:
        bag.add_topic("/geocond/image_batch", "msg_defs/msg/ImageBatch")
        bag.add_topic("/geocond/backbone_output", "msg_defs/msg/BackboneOutput")
        for b, start in enumerate((0, 2)):
            idx = np.arange(start, start + 3)
            t = 1_700_000_000_000_000_000 + b * 200_000_000
            pred = backbone(list(seq.images[idx]), seq.K[idx], idx)
            ib = make_image_batch(b, idx, seq.images[idx], seq.K[idx], t, frame_id="cam")
            bo = prediction_to_backbone_output(pred, b, make_header(t, "cam_world"), 0.0)
            bag.write("/geocond/image_batch", t, canonical_cdr(ib, "msg_defs/msg/ImageBatch"))
            bag.write("/geocond/backbone_output", t + 1, canonical_cdr(bo, "msg_defs/msg/BackboneOutput"))
    return out


def test_geocond_launch_dry_run_prints_the_graph(small_bag, tmp_path, capsys):
    from geocond_core.cli import main as geocond

    rc = geocond(["launch", "--bag", str(small_bag), "--dry-run", "--record", str(tmp_path / "rec"),
                  "--log-dir", str(tmp_path / "logs")])
    assert rc == 0
    lines = capsys.readouterr().out.splitlines()
    assert [ln.split()[3] for ln in lines] == [f"geocond_ros.nodes.{n}" for n in
                                               ("predictor", "pose_graph", "recorder", "bag_player")]
    assert all(f"--ros-args --params-file {DEFAULT_CONFIG}" in ln for ln in lines)
    assert not (tmp_path / "logs").exists() and not (tmp_path / "rec").exists()
    bad = subprocess.run([sys.executable, "-m", "geocond_ros.supervisor", "--exit-when-done"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--exit-when-done needs --bag" in bad.stderr
    assert geocond(["launch", "--bag", str(small_bag), "--loop", "--exit-when-done"]) == 2
    assert "--loop needs --bag and cannot be combined with --exit-when-done" in capsys.readouterr().err
    for flag, value in (("--max-restarts", "-1"), ("--ready-timeout", "nan"), ("--backoff", "-0.5")):
        assert geocond(["launch", "--bag", str(small_bag), "--dry-run", flag, value]) == 2  # no plan printed
        out = capsys.readouterr()
        assert out.out == "" and "must be finite and >= 0" in out.err and flag[2:].replace("-", "_") in out.err
    looped = build_graph(small_bag, loop=True)
    assert looped[-1].name == "bag_player" and "--loop" in looped[-1].argv()
    assert "--loop" not in build_graph(small_bag)[-1].argv()


def test_exit_when_done_on_a_bag_records_every_output(ros_domain, small_bag, tmp_path):
    from geocond_ros.bag import BagReader

    rec = tmp_path / "rec"
    run = _Run("--bag", str(small_bag), "--record", str(rec), "--exit-when-done", "--rate", "0", "--assessor",
               "--log-dir", str(tmp_path / "logs"), "--drain-quiet", "1.5")
    rc = run.finish(timeout=90)
    assert rc == 0, run.text
    assert "bag_player finished (exit 0)" in run.text and "graph stopped (clean)" in run.text
    for name in ("predictor", "assessor", "pose_graph", "recorder"):
        assert f"{name} stopped (exit 0)" in run.text
    assert "service /geocond/assess_edges" in (tmp_path / "logs" / "assessor.log").read_text()
    counts: dict[str, int] = {}
    for m in BagReader(rec).messages():
        counts[m.topic] = counts.get(m.topic, 0) + 1
    assert counts["/geocond/edges"] == 2 and counts["/geocond/edge_markers"] == 2
    # one estimate per array, or one for both when the second arrived during the first solve
    assert 1 <= counts["/geocond/pose_graph"] <= 2 and counts["/geocond/poses"] == counts["/geocond/pose_graph"]
    assert (tmp_path / "logs" / "predictor.log").read_text().startswith("predictor: ready")


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_restart_after_sigkill_and_sigterm_forwarded(ros_domain, tmp_path):
    from geocond_ros.bag import BagReader

    rec = tmp_path / "rec"
    run = _Run("--no-frontend", "--record", str(rec), "--backoff", "0.2", "--max-restarts", "2",
               "--log-dir", str(tmp_path / "logs"), "--status-period", "0.5")
    try:
        pid = int(run.wait_for(r"started pose_graph \(pid (\d+)\)", 30).group(1))
        pids = {m.group(1): int(m.group(2)) for m in
                (run.wait_for(rf"started ({n}) \(pid (\d+)\)", 30) for n in ("batcher", "predictor", "recorder"))}
        run.wait_for(r"pose_graph up", 30)
        os.kill(pid, signal.SIGKILL)
        run.wait_for(r"pose_graph exited \(signal SIGKILL\); restart 1/2 in 0\.2 s", 20)
        new_pid = int(run.wait_for(r"started pose_graph \(pid (\d+), restart 1\)", 20).group(1))
        mark = len(run.lines)
        run.wait_for(r"pose_graph up( \S+)? r1 ", 30, start=mark)
        assert new_pid != pid
    finally:
        run.proc.send_signal(signal.SIGTERM)
    rc = run.finish(timeout=60)
    assert rc == 128 + signal.SIGTERM, run.text
    for name in ("batcher", "predictor", "pose_graph", "recorder"):
        assert f"{name} stopped (exit 0)" in run.text, run.text
    assert "graph stopped (clean); restarts {'pose_graph': 1}" in run.text
    assert all(_gone(p) for p in [new_pid, *pids.values()])
    # the recorder closed its bag: metadata written, every topic registered
    assert (rec / "metadata.yaml").is_file()
    assert set(BagReader(rec).topics) == {t.split(":")[0] for t in RECORD_TOPICS}
