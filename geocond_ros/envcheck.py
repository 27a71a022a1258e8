"""Environment check: fail early, and clearly, when a pinned dependency is off.

The ROS 2 wheels on PyPI exist for Jazzy (what this project is built and tested on) and for
newer distros; a Kilted ``ros-rclpy`` (9.x/10.x) imports fine and then fails in odd ways
later. ``require()`` compares the installed distributions against ``CRITICAL_PINS`` (which a
test keeps equal to ``requirements.lock``) and raises :class:`EnvironmentMismatch` naming every
violated pin. Importing ``geocond_ros`` does no work; :func:`check_ros_start` (the pins, then
whether rclpy imports) runs when a node starts (:func:`geocond_ros.nodes.run_node` /
:func:`geocond_ros.nodes.init_context`) and when a ROS command of ``geocond`` runs (``play`` /
``record`` through ``run_node``, ``launch`` and ``demo`` first thing; see :mod:`geocond_ros.cli`).

Run ``python -m geocond_ros.envcheck`` for a report; set ``GEOCOND_SKIP_ENV_CHECK=1`` to skip
the start-up check (at your own risk, e.g. on a source-built ROS 2 Jazzy install).
"""

from __future__ import annotations

import os
import sys
from importlib import metadata
from typing import Callable, Mapping

#: Distribution name -> exact version this project is tested with.
CRITICAL_PINS: Mapping[str, str] = {
    "ros-rclpy": "7.1.6",
    "ros-rcl": "9.2.8",
    "ros-rmw-fastrtps-cpp": "8.4.3",
    "ros-std-msgs": "5.3.6",
    "ros-sensor-msgs": "5.3.6",
    "ros-geometry-msgs": "5.3.6",
    "ros-diagnostic-msgs": "5.3.6",
    "ros-visualization-msgs": "5.3.6",
    "ros-nav-msgs": "5.3.6",
    "ros-builtin-interfaces": "2.0.3",
    "ros-rosidl-generator-py": "0.22.2",
    "numpy": "2.4.6",
    "numba": "0.68.1",
    "torch": "2.13.0+cpu",
    "opencv-python-headless": "4.10.0.84",
    "gtsam": "4.3.0",
    "pycolmap": "4.2.1",
    "rosbags": "0.11.9",
    "mcap": "1.6.0",
}

PYTHON_VERSION = (3, 11)


class EnvironmentMismatch(RuntimeError):
    """The installed environment violates one or more pins of GeoCond-ROS."""


def find_violations(
    pins: Mapping[str, str] = CRITICAL_PINS,
    version_of: Callable[[str], str] = metadata.version,
) -> list[str]:
    """Return one human-readable line per violated pin (empty when all pins hold)."""
    problems = []
    if sys.version_info[:2] != PYTHON_VERSION:
        problems.append(
            f"python {sys.version_info.major}.{sys.version_info.minor} is running; "
            f"{PYTHON_VERSION[0]}.{PYTHON_VERSION[1]} is required"
        )
    for dist, wanted in pins.items():
        try:
            found = version_of(dist)
        except metadata.PackageNotFoundError:
            problems.append(f"{dist}=={wanted} is required but not installed")
            continue
        if found != wanted:
            hint = ""
            if dist.startswith("ros-") and found.split(".")[0] != wanted.split(".")[0]:
                hint = " (a different ROS 2 distro's wheel: only Jazzy is supported)"
            problems.append(f"{dist}=={wanted} is required but {found} is installed{hint}")
    return problems


def require(pins: Mapping[str, str] = CRITICAL_PINS) -> None:
    """Raise :class:`EnvironmentMismatch` listing every violated pin."""
    problems = find_violations(pins)
    if problems:
        raise EnvironmentMismatch(
            "GeoCond-ROS environment check failed:\n  - "
            + "\n  - ".join(problems)
            + "\nRe-create the venv with `make setup` (scripts/setup.sh installs requirements.lock)."
        )


def check_at_start() -> None:
    """The check a node or a ROS command runs before it imports rclpy (skipped with
    GEOCOND_SKIP_ENV_CHECK=1; once per process: later calls return at once)."""
    global _checked
    if _checked or os.environ.get("GEOCOND_SKIP_ENV_CHECK") == "1":
        return
    require()
    _checked = True


_checked = False


def check_ros_start() -> None:
    """What a node or a ROS command runs first: :func:`check_at_start`, then ``import rclpy``.

    Raises :class:`EnvironmentMismatch` naming every violated pin, or why rclpy cannot be
    imported (not installed, the environment not sourced)."""
    check_at_start()
    try:
        import rclpy  # noqa: F401 - the import is the check
    except ImportError as exc:
        raise EnvironmentMismatch(f"rclpy cannot be imported here ({exc}); re-create the venv with `make setup` "
                                  "and source scripts/env.sh") from exc


def one_line(exc: BaseException) -> str:
    """The check's message on one line (``<name>: error: <this>``)."""
    return " ".join(str(exc).split())


def main() -> int:
    """Print the check's verdict; exit status 1 on any violation."""
    problems = find_violations()
    if problems:
        print("GeoCond-ROS environment check FAILED:", file=sys.stderr)
        for p in problems:
            print(f"  - {p}", file=sys.stderr)
        print("Re-create the venv with `make setup`.", file=sys.stderr)
        return 1
    print(f"GeoCond-ROS environment check OK ({len(CRITICAL_PINS)} pins, python "
          f"{sys.version_info.major}.{sys.version_info.minor})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
