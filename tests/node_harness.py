"""Helpers of the node tests (test_batcher / test_frontend / test_supervisor): real nodes in
subprocesses, a probe node in the test process on the test's ROS domain (``rclpy_context``)."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
from rclpy.executors import SingleThreadedExecutor

ROOT = Path(__file__).resolve().parents[1]


def start_node(name: str, *args: str, ros_args: tuple[str, ...] = ()) -> subprocess.Popen:
    """``python -m geocond_ros.nodes.<name> ARGS --ros-args ROS_ARGS`` (environment inherited)."""
    cmd = [sys.executable, "-u", "-m", f"geocond_ros.nodes.{name}", *args]
    if ros_args:
        cmd += ["--ros-args", *ros_args]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def stop(proc: subprocess.Popen, timeout: float = 10.0) -> tuple[int, str]:
    """SIGTERM ``proc`` (if still running), wait; returns ``(exit status, output)``."""
    if proc.poll() is None:
        proc.terminate()
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return proc.returncode, out or ""


class Probe:
    """A test-side node: publishers, collecting subscriptions, ``/diagnostics`` by status name."""

    def __init__(self, context: Any, name: str = "probe") -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray

        from geocond_ros.qos import diagnostics_qos

        self.node = rclpy.create_node(name, context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.got: dict[str, list[Any]] = {}
        self.diagnostics: dict[str, list[dict[str, str]]] = {}

        def on_diag(msg: Any) -> None:
            for st in msg.status:
                values = {kv.key: kv.value for kv in st.values}
                values["_level"] = str(int.from_bytes(st.level, "little") if isinstance(st.level, bytes)
                                       else int(st.level))
                values["_message"] = st.message
                self.diagnostics.setdefault(st.name, []).append(values)

        self.node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, diagnostics_qos())

    def collect(self, topic: str, msg_type: type, qos: Any) -> Any:
        self.got.setdefault(topic, [])
        return self.node.create_subscription(msg_type, topic, self.got[topic].append, qos)

    def spin_until(self, cond: Callable[[], bool], timeout: float, proc: subprocess.Popen | None = None) -> bool:
        """Spin until ``cond()`` (True) or ``timeout`` seconds (False); stops early if ``proc`` died."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if cond():
                return True
            if proc is not None and proc.poll() is not None:
                return bool(cond())
            self.executor.spin_once(timeout_sec=0.02)
        return bool(cond())

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=min(0.02, max(0.0, end - time.monotonic())))

    def last_diag(self, name: str) -> dict[str, str]:
        return (self.diagnostics.get(name) or [{}])[-1]

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()


def keep_edge(i: int, j: int, R_ij: np.ndarray, u: float, **fields: Any) -> Any:
    """A KEEP ``msg_defs/EdgeReliability`` from frame ``i`` to ``j``: relative rotation ``R_ij``
    (translation (1, 0, 0)) as feed-forward and refined transform, uncertainty ``u``, weight
    ``exp(-u)``; ``fields`` then override any field (e.g. ``uncertainty=nan``, ``decision=9``)."""
    from geocond_core.geometry import make_se3
    from geocond_ros.conversions import matrix_to_transform
    from msg_defs.msg import EdgeReliability

    T = make_se3(R_ij, np.array([1.0, 0.0, 0.0]))
    e = EdgeReliability(frame_i=i, frame_j=j, uncertainty=u, weight=float(np.exp(-u)), gate=0.1,
                        failure_probability=0.05, decision=EdgeReliability.KEEP,
                        ff_j_from_i=matrix_to_transform(T), refined_j_from_i=matrix_to_transform(T))
    e.features = [1.0] * 7
    for k, v in fields.items():
        setattr(e, k, v)
    return e
