"""The environment check names violated pins before anything imports rclpy."""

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


def test_kilted_rclpy_fails_at_import_with_clear_message(tmp_path: Path):
    # A distribution metadata folder earlier on sys.path shadows the installed ros-rclpy 7.1.6.
    info = tmp_path / "ros_rclpy-10.0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: ros-rclpy\nVersion: 10.0.1\n")
    env = dict(os.environ, PYTHONPATH=str(tmp_path))
    env.pop("GEOCOND_SKIP_ENV_CHECK", None)
    proc = subprocess.run([sys.executable, "-c", "import geocond_ros"], env=env,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0
    assert "EnvironmentMismatch" in proc.stderr
    assert "ros-rclpy==7.1.6 is required but 10.0.1 is installed" in proc.stderr
