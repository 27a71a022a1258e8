"""NodeHealth: counters, latency statistics, level rules, and /diagnostics over real DDS."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.executors import SingleThreadedExecutor

from geocond_ros.conversions import MessageError
from geocond_ros.diagnostics import ERROR, OK, WARN, NodeHealth, attach_diagnostics, level_of


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _values(status: DiagnosticStatus) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


def test_counters_and_latency_statistics():
    h = NodeHealth("/geocond/predictor", "cpu", window=100)
    h.received(3)
    h.published(2)
    h.dropped(reason="cache full")
    h.rejected(MessageError("BackboneOutput.depth[2]: 32FC1 image 10x12 does not match depth[0] 392x518"))
    for ms in range(1, 201):  # the window keeps the last 100: 101..200 ms
        h.record_latency(ms / 1e3)
    med, p99, n = h.latency_stats()
    ref = np.arange(101, 201, dtype=float)
    assert n == 100 and med == pytest.approx(np.median(ref)) and p99 == pytest.approx(np.percentile(ref, 99))
    assert h.counts == {"received": 3, "published": 2, "rejected": 1, "dropped": 1}
    s = h.status()
    v = _values(s)
    assert (s.name, s.hardware_id) == ("/geocond/predictor", "cpu")
    assert (v["received"], v["published"], v["rejected"], v["dropped"]) == ("3", "2", "1", "1")
    assert v["latency_median_ms"] == "150.500" and v["latency_samples"] == "100"
    assert v["last_rejection"].startswith("BackboneOutput.depth[2]") and v["last_drop"] == "cache full"
    with h.timed():
        time.sleep(0.01)
    assert h.latency_stats()[2] == 100 and max(h._latency) >= 0.01
    with pytest.raises(ValueError, match="^seconds: "):
        h.record_latency(float("nan"))
    with pytest.raises(ValueError, match="^window: "):
        NodeHealth("x", window=0)
    empty = NodeHealth("x")
    assert np.isnan(empty.latency_stats()[0]) and _values(empty.status())["latency_p99_ms"] == "nan"


def test_level_rules_per_report_period():
    clock = FakeClock()
    h = NodeHealth("n", warn_latency_ms=20.0, error_latency_ms=100.0, stale_after_s=5.0, clock=clock)
    assert level_of(h.status()) == 0 and h.status().message == "OK"
    h.received(4)
    h.rejected("ImageBatch.images[1].step: 5 is smaller than width * bytes per pixel")
    s = h.status()
    assert s.level == WARN and "1 rejected: ImageBatch.images[1].step" in s.message
    h.received(2)
    assert h.status().level == OK  # the rejection was in the previous period
    h.received(2)
    h.rejected("a")
    h.rejected("b")
    s = h.status()
    assert s.level == ERROR and "all 2 inputs of the period rejected: b" in s.message
    h.dropped(3)
    assert h.status(mark=False).level == WARN and h.status().message == "3 dropped"
    for _ in range(10):
        h.record_latency(0.03)  # median 30 ms > 20 ms
    assert h.status().level == WARN and "median latency 30.0 ms > 20 ms" in h.status().message
    h.record_latency(5.0)
    h.record_latency(5.0)  # p99 > 100 ms
    assert h.status().level == ERROR
    h2 = NodeHealth("m", stale_after_s=5.0, clock=clock)
    assert h2.status().level == OK
    clock.t += 6.0
    assert h2.status().level == WARN and "no input for 6.0 s" in h2.status().message
    h2.received()
    assert h2.status().level == OK
    h2.set_error("checkpoint models/head.pt: feature order mismatch")
    assert h2.status().level == ERROR and h2.status().message.startswith("checkpoint")
    h2.clear_error()
    h2.set_warning("running without calibration")
    assert h2.status().level == WARN
    h2.set_warning("")
    h2.set_value("model_id", "geocond-v1@abc")
    s = h2.status()
    assert s.level == OK and _values(s)["model_id"] == "geocond-v1@abc"


def test_thread_safe_counting():
    h = NodeHealth("t")

    def work():
        for _ in range(2000):
            h.received()
            h.record_latency(0.001)

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert h.counts["received"] == 8000 and h.latency_stats()[2] == 1000


def test_diagnostics_published_on_a_timer(rclpy_context):
    node = rclpy.create_node("health_node", context=rclpy_context)
    listener = rclpy.create_node("diag_listener", context=rclpy_context)
    got: list[DiagnosticArray] = []
    listener.create_subscription(DiagnosticArray, "/diagnostics", got.append, 10)
    health = NodeHealth(node.get_fully_qualified_name())
    attach_diagnostics(node, health, period_s=0.1)
    health.received(5)
    health.published(5)
    ex = SingleThreadedExecutor(context=rclpy_context)
    ex.add_node(node)
    ex.add_node(listener)
    deadline = time.monotonic() + 15
    while len(got) < 2 and time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.05)
    ex.shutdown()
    node.destroy_node()
    listener.destroy_node()
    assert len(got) >= 2
    st = got[-1].status[0]
    assert st.name == "/health_node" and st.level == OK
    assert _values(st)["received"] == "5" and _values(st)["published"] == "5"
    assert got[-1].header.stamp.sec > 0
    with pytest.raises(ValueError, match="^period_s: "):
        attach_diagnostics(node, health, period_s=0)
