"""The environment check names violated pins before anything imports rclpy: when a node starts or a
ROS command runs, never at import."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

from geocond_ros.envcheck import CRITICAL_PINS, find_violations

ROOT = Path(__file__).resolve().parents[2]


def _lock_pins() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "requirements.lock").read_text().splitlines():
        m = re.fullmatch(r"([A-Za-z0-9_.\-]+)==(\S+)", line.strip())
        if m:
            pins[m.group(1).lower().replace("_", "-")] = m.group(2)
    return pins


def test_critical_pins_agree_with_lock_file():
    lock = _lock_pins()
    for dist, version in CRITICAL_PINS.items():
        assert lock.get(dist) == version, f"{dist}: envcheck pins {version}, requirements.lock {lock.get(dist)}"


def test_every_lock_line_is_pinned_exactly():
    lines = [ln for ln in (ROOT / "requirements.lock").read_text().splitlines() if ln and not ln.startswith("#")]
    assert lines and all(re.fullmatch(r"[A-Za-z0-9_.\-]+==\S+", ln) for ln in lines)


def test_installed_environment_passes():
    assert find_violations() == []


def test_violations_are_named():
    fake = {"ros-rclpy": "10.0.1", "numpy": "2.4.6"}
    problems = find_violations({"ros-rclpy": "7.1.6", "numpy": "2.4.6"}, version_of=fake.__getitem__)
    assert len(problems) == 1
    assert "ros-rclpy==7.1.6 is required but 10.0.1 is installed" in problems[0]
    assert "Jazzy" in problems[0]


def _kilted_env(tmp_path: Path) -> dict[str, str]:
    """A distribution metadata folder earlier on sys.path shadows the installed ros-rclpy 7.1.6."""
    info = tmp_path / "ros_rclpy-10.0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: ros-rclpy\nVersion: 10.0.1\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), str(ROOT)]))
    env.pop("GEOCOND_SKIP_ENV_CHECK", None)
    return env


def test_import_does_no_work_under_a_kilted_rclpy(tmp_path: Path):
    # Importing the package (and its CLI plugin) runs no check and imports no rclpy: issue 17.
    code = ("import sys, geocond_ros, geocond_ros.cli, geocond_ros.nodes.batcher; "
            "assert 'rclpy' not in sys.modules, 'rclpy imported'")
    proc = subprocess.run([sys.executable, "-c", code], env=_kilted_env(tmp_path),
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr


def test_kilted_rclpy_fails_when_a_node_starts_with_clear_message(tmp_path: Path):
    # The check moved from import time to node start (run_node): same message, before any rclpy import.
    proc = subprocess.run([sys.executable, "-m", "geocond_ros.nodes.recorder", "--output", str(tmp_path / "rec"),
                           "--topic", "/x"], env=_kilted_env(tmp_path), capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "recorder: error: GeoCond-ROS environment check failed" in proc.stderr
    assert "ros-rclpy==7.1.6 is required but 10.0.1 is installed" in proc.stderr
    assert not (tmp_path / "rec").exists()


def test_kilted_rclpy_fails_when_a_ros_command_runs_with_one_line(tmp_path: Path):
    env = _kilted_env(tmp_path)
    cases = ((["play", "bags/demo"], "bag_player"), (["ros", "record", str(tmp_path / "rec"), "--topic", "/x"], "recorder"),
             (["launch", "--dry-run"], "geocond launch"))
    for argv, prefix in cases:
        proc = subprocess.run([sys.executable, "-m", "geocond_core.cli", *argv], env=env, cwd=ROOT,
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2, (argv, proc.stderr)
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1, proc.stderr
        assert lines[0].startswith(f"{prefix}: error: GeoCond-ROS environment check failed: "), lines[0]
        assert "ros-rclpy==7.1.6 is required but 10.0.1 is installed" in lines[0]
    assert not (tmp_path / "rec").exists()
