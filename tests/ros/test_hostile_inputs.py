"""Regression tests of the defects a hostile tester found (issue 16) and of the one-line CLI
errors (issue 14, item 5): bad node parameters, forged checkpoints, planted symbolic links,
scene-folder paths leaving the folder, size guards, silent wrong results and unclear messages.

Each test failed before its fix. Node tests run real nodes: in-process construction on a real
rclpy context for the many parameter refusals (fast), and node processes over DDS on loopback
for the exit status, the one-line message and /diagnostics.
"""

from __future__ import annotations

import importlib
import json
import math
import os
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from geocond_core.cli import HelpFormatter, build_parser, main
from geocond_core.errors import GeoCondError, SizeLimitError
from geocond_core.learn.head import CheckpointError, load_checkpoint, save_checkpoint
from geocond_core.data.scene_folder import SceneFolderError, load_scene_folder, write_scene_folder

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ROOT / "geocond_core" / "models" / "geocond_indoor.pt"
NODES = ("batcher", "frontend", "predictor", "pose_graph", "bag_player", "recorder", "assessor")


# =========================================================================== nodes
def _bad_values(limit):
    """Values just outside ``limit`` (and NaN for a float range)."""
    if limit.choices is not None:
        return ["bogus"]
    out = []
    if limit.lo is not None:
        out.append(limit.lo if limit.lo_open else limit.lo - 1)
    if limit.hi is not None:
        out.append(limit.hi if limit.hi_open else limit.hi + 1)
    return out


def _cases():
    for node in NODES:
        mod = importlib.import_module(f"geocond_ros.nodes.{node}")
        for name, limit in mod.LIMITS.items():
            default = mod.PARAMETERS[name][0]
            for v in _bad_values(limit):
                yield node, name, (float(v) if isinstance(default, float) else
                                   int(v) if isinstance(default, int) else v)
            if isinstance(default, float):
                yield node, name, math.nan


def test_every_numeric_parameter_of_every_node_has_a_range_its_default_meets():
    for node in NODES:
        mod = importlib.import_module(f"geocond_ros.nodes.{node}")
        numeric = {k for k, (d, _) in mod.PARAMETERS.items() if isinstance(d, (int, float)) and not isinstance(d, bool)}
        assert numeric <= set(mod.LIMITS), (node, numeric - set(mod.LIMITS))
        for name, limit in mod.LIMITS.items():
            limit.check(name, mod.PARAMETERS[name][0])


def _construct(ctx, node: str, params: dict):
    from rclpy.parameter import Parameter

    mod = importlib.import_module(f"geocond_ros.nodes.{node}")
    n = mod._node_class()(ctx, [Parameter(k, value=v) for k, v in params.items()], None)
    n.executor_.shutdown()
    n.destroy_node()
    return n


def test_out_of_range_parameters_are_refused_at_start_up(rclpy_context):
    """Defect 1: every numeric parameter of every node below / above its range (and NaN) is refused
    with a message naming it (queue_size:=0 used to start and die later); the first bad value of
    each kind per node is refused by the real node while it is built, before anything else."""
    from rclpy.parameter import Parameter

    from geocond_ros.nodes import ParameterError, coerce_parameter

    cases = list(_cases())
    assert len(cases) > 60
    for node, name, value in cases:
        mod = importlib.import_module(f"geocond_ros.nodes.{node}")
        default, limit = mod.PARAMETERS[name][0], mod.LIMITS[name]
        with pytest.raises(ParameterError, match=rf"^{name}: must be") as e:
            limit.check(name, coerce_parameter(name, Parameter(name, value=value).value, default, limit))
        assert "\n" not in str(e.value)
    built = {}
    for node, name, value in cases:  # through the node: one integer, one float, one choice per node
        kind = type(value).__name__
        if (node, kind) in built:
            continue
        built[node, kind] = name
        with pytest.raises(ParameterError, match=rf"^{name}: must be"):
            _construct(rclpy_context, node, {name: value})
    assert len(built) >= 12, built


def test_parameter_values_as_users_type_them(rclpy_context):
    """Defect 2: refinement:=off arrives as a boolean and gate_threshold:=1 as an integer."""
    from geocond_ros.nodes import ParameterError

    n = _construct(rclpy_context, "predictor", {"refinement": False, "gate_threshold": 1, "queue_size": 8.0,
                                                "retain_freed_memory": 0})
    assert (n.params["refinement"], n.params["gate_threshold"], n.params["queue_size"]) == ("off", 1.0, 8)
    assert n.params["retain_freed_memory"] is False
    assert type(n.params["gate_threshold"]) is float and type(n.params["queue_size"]) is int
    f = _construct(rclpy_context, "pose_graph", {"use_weights": "no"})
    assert f.params["use_weights"] is False
    with pytest.raises(ParameterError, match=r"refinement: got the boolean true .*quote"):
        _construct(rclpy_context, "predictor", {"refinement": True})
    with pytest.raises(ParameterError, match=r"queue_size: must be an integer, got 2.5"):
        _construct(rclpy_context, "predictor", {"queue_size": 2.5})
    with pytest.raises(ParameterError, match=r"gamma: must be a number, got 'fast'"):
        _construct(rclpy_context, "predictor", {"gamma": "fast"})


def _run_node(node: str, *ros_args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-u", "-m", f"geocond_ros.nodes.{node}", "--ros-args", *ros_args]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def test_node_process_refuses_a_bad_parameter_with_one_line_and_exit_2(ros_domain):
    proc = _run_node("predictor", "-p", "queue_size:=0")
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in (proc.stdout + proc.stderr).splitlines() if ln.strip()]
    assert lines == ["predictor: error: queue_size: must be an integer >= 1 and <= 100000, got 0"], lines


def test_predictor_takes_refinement_off_and_reports_a_rejecting_stream_as_error(rclpy_context):
    """Defects 2 and 3: the process starts with refinement:=off and gate_threshold:=1; after 12 garbage
    batches /diagnostics stays ERROR for the sliding window, not OK after one report period."""
    from rclpy.duration import Duration

    from geocond_ros.qos import output_qos
    from msg_defs.msg import ImageBatch
    from node_harness import Probe, start_node, stop

    proc = start_node("predictor", ros_args=("-p", "refinement:=off", "-p", "gate_threshold:=1",
                                             "-p", "diagnostics_period:=0.2"))
    probe = Probe(rclpy_context)
    try:
        pub = probe.node.create_publisher(ImageBatch, "/geocond/image_batch", output_qos(50))
        assert probe.spin_until(lambda: pub.get_subscription_count() >= 1, 60, proc), "predictor did not subscribe"
        for _ in range(12):  # acknowledged one by one: a burst would overrun the node's 10-deep reader queue
            pub.publish(b"\x00\x01\x00\x00garbage-garbage")
            assert pub.wait_for_all_acked(Duration(seconds=20))
        name = "/predictor"
        assert probe.spin_until(lambda: probe.last_diag(name).get("rejected") == "12", 30, proc), \
            (probe.last_diag(name), list(probe.diagnostics))
        probe.spin_for(1.0)  # five report periods with no input
        last = probe.last_diag(name)
        assert last["_level"] == "2", last
        assert "12 of 12 inputs rejected or dropped in the last 30 s" in last["_message"], last["_message"]
    finally:
        probe.close()
        rc, out = stop(proc)
    assert "ready" in out and "refinement off" in out, out
    assert rc == 0 and "Traceback" not in out, out


def test_health_window_judges_the_share_of_bad_inputs():
    from geocond_ros.diagnostics import ERROR, OK, WARN, NodeHealth

    class Clock:
        t = 100.0

        def __call__(self):
            return self.t

    clock = Clock()
    h = NodeHealth("n", clock=clock)
    h.received(24)
    h.dropped(23, "evicted from the match cache")
    assert h.status().level == ERROR
    clock.t += 2.0
    s = h.status()  # a clean report period, but the window still holds 23 of 24
    assert s.level == ERROR and "23 of 24 inputs rejected or dropped" in s.message
    clock.t += 31.0
    assert h.status().level == OK
    h.received(12)
    h.rejected("x", 4)
    h.status()
    assert h.status().level == WARN  # 4 of 12 = 0.33 >= 0.25


# =========================================================================== checkpoints
def _payload():
    return torch.load(SHIPPED, weights_only=True)


def test_checkpoint_with_nan_calibration_or_weights_is_refused(tmp_path):
    """Defect 4: NaN in the calibration made every failure_probability NaN; NaN weights are blamed on
    the checkpoint at load, not on a BackboneOutput later."""
    p = _payload()
    p["calibration"]["a"] = float("nan")
    torch.save(p, tmp_path / "cal.pt")
    with pytest.raises(CheckpointError, match=r"cal\.pt: calibration\.a must be a finite number"):
        load_checkpoint(tmp_path / "cal.pt")
    p = _payload()
    p["state_dict"]["trunk.0.weight"][0, 0] = float("nan")
    torch.save(p, tmp_path / "w.pt")
    with pytest.raises(CheckpointError, match=r"weights trunk\.0\.weight holds 1 non-finite value .*corrupt"):
        load_checkpoint(tmp_path / "w.pt")
    p = _payload()
    p["mean"][3] = float("inf")
    torch.save(p, tmp_path / "m.pt")
    with pytest.raises(CheckpointError, match=r"standardisation mean holds 1 non-finite"):
        load_checkpoint(tmp_path / "m.pt")


def test_predictor_refuses_a_nan_checkpoint_at_start_up(rclpy_context, tmp_path):
    p = _payload()
    p["calibration"]["b"] = float("nan")
    torch.save(p, tmp_path / "nan.pt")
    with pytest.raises(CheckpointError, match="calibration.b"):
        _construct(rclpy_context, "predictor", {"model": str(tmp_path / "nan.pt")})


def test_checkpoint_architecture_and_size_are_bounded_before_building(tmp_path, monkeypatch):
    """Defect 5: hidden = 2e8 allocated > 4 GB; now refused before any tensor is built."""
    p = _payload()
    p["config"]["hidden"] = 200_000_000
    torch.save(p, tmp_path / "big.pt")
    t0 = time.perf_counter()
    with pytest.raises(CheckpointError, match=r"config\.hidden must be an integer in \[1, 4096\], got 200000000"):
        load_checkpoint(tmp_path / "big.pt")
    assert time.perf_counter() - t0 < 5.0
    for key, value, pattern in (("in_dim", 15, "config.in_dim must be 14"), ("dropout", 1.5, "config.dropout"),
                                ("hidden", True, "config.hidden")):
        p = _payload()
        p["config"][key] = value
        torch.save(p, tmp_path / "c.pt")
        with pytest.raises(CheckpointError, match=pattern):
            load_checkpoint(tmp_path / "c.pt")
    monkeypatch.setenv("GEOCOND_MAX_FILE_BYTES", "1000")
    with pytest.raises(CheckpointError, match=r"larger than any GeoCond checkpoint \(limit 1000 bytes\)"):
        load_checkpoint(SHIPPED)


def test_cli_turns_known_errors_into_one_line(tmp_path, capsys):
    """Issue 14 item 5: a random file as --model, a damaged bag, a NaN in K, a deleted image: one line
    ``geocond <command>: error: ...`` and exit 2; --debug adds the traceback."""
    rnd = tmp_path / "random.pt"
    rnd.write_bytes(np.random.default_rng(0).bytes(5000))
    assert main(["eval", str(ROOT / "bags" / "demo"), "--model", str(rnd), "--report", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("geocond eval: error: ") and "not a readable GeoCond checkpoint" \
        in err and "weights_only" not in err, err
    folder = tmp_path / "s"
    img = np.zeros((24, 32, 3), np.uint8)
    img[4:20, 5:9] = 200
    write_scene_folder(folder, [img, img, img], np.array([[30.0, 0, 15.5], [0, 30, 11.5], [0, 0, 1]]), np.stack([np.eye(4)] * 3))
    doc = json.loads((folder / "scene.json").read_text())
    doc["frames"][1]["K"][0][0] = float("nan")
    (folder / "scene.json").write_text(json.dumps(doc))
    assert main(["eval", str(folder), "--report", str(tmp_path / "r2")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("geocond eval: error: ") and "frames[1] (id 1): K:" in err, err
    doc["frames"][1]["K"][0][0] = 30.0
    (folder / "scene.json").write_text(json.dumps(doc))
    (folder / "images" / "000002.png").unlink()
    assert main(["--debug", "eval", str(folder), "--report", str(tmp_path / "r3")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and err.strip().splitlines()[-1] == (
        f"geocond eval: error: {folder / 'scene.json'}: frames[2] (id 2): image: images/000002.png: missing or not "
        "a readable image")
    cut = tmp_path / "cut.mcap"
    data = next((ROOT / "bags" / "demo").glob("*.mcap")).read_bytes()
    cut.write_bytes(data[:4096])
    assert main(["eval", str(cut), "--report", str(tmp_path / "r4")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("geocond eval: error: ") and "cut.mcap" in err, err


def test_help_shows_a_text_and_the_default_of_every_option():
    """Defect 12: every option of every subcommand has help text and shows its default."""
    import argparse

    def walk(parser, path):
        for a in parser._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sub in a.choices.items():
                    assert sub.formatter_class is HelpFormatter, path + [name]
                    yield from walk(sub, path + [name])
            elif a.option_strings and not isinstance(a, (argparse._HelpAction, argparse._VersionAction)):
                yield path, a

    fmt = HelpFormatter("geocond")
    seen = 0
    for path, action in walk(build_parser(), []):
        seen += 1
        assert action.help, (path, action.option_strings)
        shown = fmt._get_help_string(action)
        assert "default" in shown.lower() or "(required)" in shown, (path, action.option_strings, shown)
    assert seen > 100
    text = build_parser()._subparsers._group_actions[0].choices["render"].format_help()
    assert "(default: 320)" in text and "(default: 240)" in text and "(default: mixed)" in text


# =========================================================================== files and folders
def test_demo_checks_its_inputs_before_touching_out_and_never_deletes_a_foreign_folder(tmp_path, capsys):
    """Defect 6: ``geocond demo --out D --bag /nonexistent`` deleted D's contents first."""
    from geocond_ros.demo import MARKER, prepare_out

    d = tmp_path / "D"
    d.mkdir()
    (d / "thesis.tex").write_text("years of work")
    assert main(["demo", "--out", str(d), "--bag", "/nonexistent"]) == 2
    assert "--bag: /nonexistent: no such bag" in capsys.readouterr().err
    assert (d / "thesis.tex").read_text() == "years of work"
    with pytest.raises(GeoCondError, match="was not created by geocond demo; nothing was changed"):
        prepare_out(d)
    assert (d / "thesis.tex").is_file()
    own = tmp_path / "own"
    prepare_out(own)
    (own / "outputs").mkdir()
    (own / "outputs" / "old.mcap").write_text("x")
    (own / "notes.txt").write_text("mine")
    prepare_out(own)  # a folder it made: only its own outputs go
    assert (own / MARKER).is_file() and not (own / "outputs").exists() and (own / "notes.txt").is_file()


def test_outputs_never_follow_planted_symlinks(tmp_path, capsys):
    """Defect 7: render and eval --report wrote through links planted in the output folder."""
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    out = tmp_path / "out"
    (out / "images").mkdir(parents=True)
    os.symlink(victim, out / "images" / "000000.png")
    t0 = time.perf_counter()
    assert main(["render", str(out), "--frames", "1", "--width", "32", "--height", "24", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "holds a symbolic link" in err and "000000.png" in err and err.count("\n") == 1, err
    rep = tmp_path / "rep"
    rep.mkdir()
    os.symlink(victim, rep / "report.md")
    assert main(["eval", str(ROOT / "bags" / "demo"), "--report", str(rep)]) == 2
    assert "--report" in capsys.readouterr().err
    # every subcommand's --report is checked the same way, before its work
    for argv in (["covariance", "eval", str(tmp_path / "no-table"), "--model", str(SHIPPED), "--report", str(rep)],
                 ["control", "posegraph", "--table", str(tmp_path / "no-table"), "--report", str(rep)]):
        assert main(argv) == 2, argv
        assert "holds a symbolic link" in capsys.readouterr().err, argv
    assert time.perf_counter() - t0 < 30  # refused before any rendering / evaluation
    assert victim.read_text() == "precious"
    # a link planted after the check is replaced by the atomic rename, not followed
    from geocond_core.safe_io import write_bytes

    late = tmp_path / "late"
    late.mkdir()
    os.symlink(victim, late / "x.png")
    write_bytes(late / "x.png", b"new")
    assert victim.read_text() == "precious" and not (late / "x.png").is_symlink()
    file_out = tmp_path / "a_file"
    file_out.write_text("")
    assert main(["render", str(file_out), "--frames", "1", "--quiet"]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err


def _tiny_folder(root: Path, n: int = 3, size=(32, 24)) -> Path:
    W, H = size
    img = np.zeros((H, W, 3), np.uint8)
    img[3:H - 3, 4:9] = 180
    K = np.array([[30.0, 0, (W - 1) / 2], [0, 30, (H - 1) / 2], [0, 0, 1]])
    write_scene_folder(root, [img] * n, K, np.stack([np.eye(4)] * n), [np.ones((H, W), np.float32)] * n)
    return root


def _edit(root: Path, fn) -> Path:
    doc = json.loads((root / "scene.json").read_text())
    fn(doc)
    (root / "scene.json").write_text(json.dumps(doc))
    return root


def test_scene_folder_paths_stay_inside_the_folder(tmp_path):
    """Defect 8: absolute paths, .. and links out of the folder; not-found vs undecodable."""
    outside = tmp_path / "elsewhere.png"
    cv2.imwrite(str(outside), np.zeros((24, 32, 3), np.uint8))
    root = _tiny_folder(tmp_path / "s")
    for value, pattern in ((str(outside), "leaves the scene folder"), ("../elsewhere.png", "leaves the scene folder")):
        _edit(root, lambda d: d["frames"][0].__setitem__("image", value))
        with pytest.raises(SceneFolderError, match=rf"frames\[0\] \(id 0\): image: .*{pattern}"):
            load_scene_folder(root)
        assert load_scene_folder(root, allow_outside=True).frame(0).image.resolve() == outside.resolve()
    os.symlink(outside, root / "images" / "link.png")
    _edit(root, lambda d: d["frames"][0].__setitem__("image", "images/link.png"))
    with pytest.raises(SceneFolderError, match="leads out of the scene folder through a symbolic link"):
        load_scene_folder(root)
    _edit(root, lambda d: d["frames"][0].__setitem__("image", "images/probe.png"))
    with pytest.raises(SceneFolderError) as missing:
        load_scene_folder(root)
    (root / "images" / "probe.png").write_bytes(b"not an image at all")
    with pytest.raises(SceneFolderError) as undecodable:
        load_scene_folder(root)
    assert str(missing.value) == str(undecodable.value)
    assert str(missing.value).endswith("image: images/probe.png: missing or not a readable image")


def _png_header(W: int, H: int) -> bytes:
    """A PNG whose header declares W x H (its pixel data is cut off)."""
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", W, H, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 64))


def test_size_guards_refuse_before_decoding_or_rendering(tmp_path, monkeypatch, capsys):
    """Defect 9: 10000 x 10000 frames, --width 100000, --frames 100000."""
    root = _tiny_folder(tmp_path / "s")
    (root / "images" / "000001.png").write_bytes(_png_header(10000, 10000))
    with pytest.raises(SizeLimitError, match=r"frames\[1\] \(id 1\): image: 000001.png is 10000x10000, above the "
                                             r"limit of 16777216 pixels \(GEOCOND_MAX_IMAGE_PIXELS\)"):
        load_scene_folder(root)
    monkeypatch.setenv("GEOCOND_MAX_IMAGE_PIXELS", "100")
    with pytest.raises(SizeLimitError, match="000000.png is 32x24, above the limit of 100 pixels"):
        load_scene_folder(_tiny_folder(tmp_path / "t"))
    monkeypatch.delenv("GEOCOND_MAX_IMAGE_PIXELS")
    t0 = time.perf_counter()
    assert main(["render", str(tmp_path / "w"), "--width", "100000", "--quiet"]) == 2
    assert "100000x240 = 24000000 pixels is above the limit" in capsys.readouterr().err
    assert main(["render", str(tmp_path / "f"), "--frames", "100000", "--quiet"]) == 2
    assert "--frames: 100000 is above the limit of 10000 (GEOCOND_MAX_FRAMES)" in capsys.readouterr().err
    assert time.perf_counter() - t0 < 10


def test_render_streams_frames_to_disk(tmp_path, monkeypatch):
    """Defect 9: every frame was held in memory until the end; now each is on disk once rendered."""
    import geocond_core.data.synth.render as render

    real, calls = render.render_frame, []

    def failing_third(*a, **kw):
        calls.append(1)
        if len(calls) == 3:
            raise MemoryError("simulated")
        return real(*a, **kw)

    monkeypatch.setattr(render, "render_frame", failing_third)
    out = tmp_path / "s"
    with pytest.raises(MemoryError):
        render.render_scene_to_folder(out, "object", 5, "orbit", 0, 32, 24)
    assert sorted(p.name for p in (out / "images").iterdir()) == ["000000.png", "000001.png"]
    assert not (out / "scene.json").exists()


def test_silent_wrong_inputs_are_refused(tmp_path):
    """Defect 10: all-NaN or complex depth, fx = 1e-300 / 1e300, cx = 1e6."""
    root = _tiny_folder(tmp_path / "s")
    np.save(root / "depth" / "000000.npy", np.full((24, 32), np.nan, np.float32))
    sf = load_scene_folder(root)
    with pytest.raises(SceneFolderError, match=r"frame 0: depth: .*no valid value"):
        sf.depth(0)
    np.save(root / "depth" / "000001.npy", np.ones((24, 32), np.complex64))
    with pytest.raises(SceneFolderError, match=r"frame 1: depth: .*expected a 2-D real-valued array, got complex64"):
        sf.depth(1)
    for r, c, v, pattern in ((0, 0, 1e-300, "fx = 1e-300 px is implausible"), (1, 1, 1e300, "fy = 1e\\+300 px"),
                             (0, 2, 1e6, r"principal point \(1e\+06, 11.5\) lies far outside the 32x24 image")):
        fresh = _tiny_folder(tmp_path / f"k{r}{c}")
        _edit(fresh, lambda d: d["frames"][2]["K"][r].__setitem__(c, v))
        with pytest.raises(SceneFolderError, match=rf"frames\[2\] \(id 2\): K: {pattern}"):
            load_scene_folder(fresh)


def test_unclear_failures_get_clear_messages(tmp_path):
    """Defect 11: empty tuples, deep JSON, mixed sizes, a 1x1 image, a rotation off by 1e-4."""
    from geocond_core.prediction import Prediction, PredictionError

    root = _tiny_folder(tmp_path / "s")
    _edit(root, lambda d: d.__setitem__("tuples", []))
    with pytest.raises(SceneFolderError, match=r"tuples: empty list"):
        load_scene_folder(root)
    _edit(root, lambda d: d.pop("tuples"))
    (root / "scene.json").write_text("[" * 100000 + "]" * 100000)
    with pytest.raises(SceneFolderError, match="nested too deeply"):
        load_scene_folder(root)
    mixed = _tiny_folder(tmp_path / "m")
    cv2.imwrite(str(mixed / "images" / "000002.png"), np.zeros((30, 40, 3), np.uint8))
    with pytest.raises(SceneFolderError, match=r"mixed image sizes: 000000.png is 32x24, 000002.png is 40x30"):
        load_scene_folder(mixed)
    one = _tiny_folder(tmp_path / "one")
    cv2.imwrite(str(one / "images" / "000001.png"), np.zeros((1, 1, 3), np.uint8))
    with pytest.raises(SceneFolderError, match=r"frames\[1\] \(id 1\): image: 000001.png is 1x1; at least"):
        load_scene_folder(one)
    rot = _tiny_folder(tmp_path / "r")
    R = np.eye(3) * (1 + 4e-5)  # every |R R^T - I| entry 8e-5 < 1e-4, ||.||_F = 1.4e-4 > 1e-4
    T = np.eye(4)
    T[:3, :3] = R
    with pytest.raises(PredictionError):  # the stricter check further down the pipeline
        Prediction.from_arrays(extrinsics=np.stack([T, np.eye(4)]),
                               intrinsics=np.stack([np.array([[30.0, 0, 15.5], [0, 30, 11.5], [0, 0, 1]])] * 2),
                               depth=np.ones((2, 24, 32), np.float32))
    _edit(rot, lambda d: d["frames"][1].__setitem__("cam_from_world", T.tolist()))
    with pytest.raises(SceneFolderError, match=r"frames\[1\] \(id 1\): cam_from_world: rotation block is not a proper"):
        load_scene_folder(rot)


def test_play_of_an_empty_file_names_it(ros_domain, tmp_path, capsys):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    assert main(["play", str(empty)]) == 2
    assert f"bag {empty}: empty file (0 bytes), not an MCAP bag" in capsys.readouterr().err


def test_eval_refuses_a_single_pair_before_running_or_writing_anything(tmp_path, capsys):
    """Defect 11: a single 2-frame tuple wrote a report, then failed with KeyError: 'geocond'."""
    root = _tiny_folder(tmp_path / "s", n=2)
    _edit(root, lambda d: d.__setitem__("tuples", [[0, 1]]))
    rep = tmp_path / "rep"
    t0 = time.perf_counter()
    assert main(["eval", str(root), "--report", str(rep)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "gives 1 pair(s); ranking metrics (AUSE, Spearman) need at least 2" in err, err
    assert time.perf_counter() - t0 < 20 and not any(rep.iterdir())


def test_eval_of_a_bag_names_a_foreign_message_type_and_counts_copied_bags_once(tmp_path, capsys):
    """Defects 10 and 11: an unknown message type said "malformed CDR"; two copies of one bag in a
    folder were evaluated as 240 edges."""
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    from geocond_ros.bag import BagWriter
    from geocond_ros.offline import RepeatedBatchWarning, read_bag_batches

    with BagWriter(tmp_path / "foreign") as w:
        w.add_topic("/geocond/image_batch", "std_msgs/msg/String")
        w.write("/geocond/image_batch", 1, serialize_message(String(data="hello")))
    assert main(["eval", str(tmp_path / "foreign"), "--report", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "topic /geocond/image_batch holds std_msgs/msg/String messages, expected msg_defs/msg/ImageBatch" in err
    twice = tmp_path / "twice"
    twice.mkdir()
    src = next((ROOT / "bags" / "demo").glob("*.mcap"))
    for name in ("a.mcap", "b.mcap"):
        os.link(src, twice / name) if src.stat().st_dev == twice.stat().st_dev else twice.joinpath(name).write_bytes(
            src.read_bytes())
    once = twice.parent / "once"
    once.mkdir()
    (once / "a.mcap").symlink_to(twice / "a.mcap")
    single = [int(e["output"].batch_id) for e in read_bag_batches(once)]
    with pytest.warns(RepeatedBatchWarning, match="repeated message"):
        ids = [int(e["output"].batch_id) for e in read_bag_batches(twice)]
    assert len(single) >= 12 and ids == single  # each batch once, not twice
