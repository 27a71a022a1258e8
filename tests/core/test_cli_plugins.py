"""geocond_core.cli loads its ``geocond.commands`` plugins (geocond_ros.cli) without depending on them:
the core commands work when the ROS side cannot be imported, and the ROS commands then fail with one
line naming why. Real subprocesses; the ROS side is made unimportable by a PYTHONPATH shim."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _shim(tmp_path: Path, package: str) -> dict[str, str]:
    """An environment whose ``import <package>`` raises ImportError (a shim package first on sys.path)."""
    pkg = tmp_path / "shim" / package
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text(f'raise ImportError("No module named {package!r} (test shim)")\n')
    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path / "shim"), str(ROOT)]),
                GEOCOND_TEST_CWD=str(tmp_path))


def _geocond(env: dict[str, str], *argv: str) -> subprocess.CompletedProcess:
    # Not run in ROOT: ``-m`` puts the working folder first on sys.path, ahead of the shim.
    return subprocess.run([sys.executable, "-m", "geocond_core.cli", *argv], env=env, cwd=env["GEOCOND_TEST_CWD"],
                          capture_output=True, text=True, timeout=120)


def test_core_help_without_geocond_ros(tmp_path: Path):
    env = _shim(tmp_path, "geocond_ros")
    proc = _geocond(env, "train", "--help")
    assert proc.returncode == 0, proc.stderr
    assert "usage: geocond train" in proc.stdout
    top = _geocond(env, "--help")
    assert top.returncode == 0, top.stderr
    assert "ros" in top.stdout and "unavailable" in top.stdout
    helped = _geocond(env, "ros", "--help")
    assert helped.returncode == 0 and "Unavailable: plugin geocond_ros.cli:register" in helped.stdout
    for argv in (["ros", "play", str(ROOT / "bags" / "demo"), "--loop"], ["ros"]):
        proc = _geocond(env, *argv)
        assert proc.returncode == 2, (argv, proc.stdout, proc.stderr)
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1, proc.stderr
        assert lines[0].startswith("geocond ros: error: the 'ros' commands are unavailable: plugin "
                                   "geocond_ros.cli:register could not be loaded: ImportError: "), lines[0]
        assert "No module named 'geocond_ros' (test shim)" in lines[0]
    # geocond eval of a bag needs the ROS evaluation source: one line naming it, not a traceback
    proc = _geocond(env, "eval", str(ROOT / "bags" / "demo"), "--report", str(tmp_path / "report"))
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "could not be loaded: geocond_ros.offline:EVAL_SOURCE (ImportError" in lines[0], lines


def test_core_help_without_rclpy(tmp_path: Path):
    env = _shim(tmp_path, "rclpy")
    proc = _geocond(env, "train", "--help")
    assert proc.returncode == 0, proc.stderr
    assert "usage: geocond train" in proc.stdout
    assert _geocond(env, "ros", "play", "--help").returncode == 0  # registering imports no rclpy
    cases = ((["play", str(ROOT / "bags" / "demo")], "bag_player"),
             (["ros", "record", str(tmp_path / "rec"), "--topic", "/x"], "recorder"),
             (["ros", "launch", "--dry-run"], "geocond launch"))
    for argv, prefix in cases:  # the check of a starting node / ROS command, before any work
        proc = _geocond(env, *argv)
        assert proc.returncode == 2, (argv, proc.stdout, proc.stderr)
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1, proc.stderr
        assert lines[0].startswith(f"{prefix}: error: rclpy cannot be imported here "), lines[0]
        assert "No module named 'rclpy' (test shim)" in lines[0]
        assert not proc.stdout.strip(), proc.stdout
    assert not (tmp_path / "rec").exists()


def test_parsers_load_no_model_code(tmp_path: Path):
    """Building every parser (``geocond --help``, the ROS plugin's included) imports no torch, numba,
    scipy.stats, gtsam or pycolmap: the commands import what they run."""
    heavy = ("torch", "numba", "scipy.stats", "gtsam", "pycolmap")
    code = ("import sys; from geocond_core.cli import build_parser; build_parser(); "
            f"print(','.join(m for m in {heavy!r} if m in sys.modules))")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-c", code], env=env, cwd=tmp_path, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "", f"parsers imported {proc.stdout.strip()}"
