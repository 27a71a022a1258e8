"""Shared fixtures: every ROS test gets its own DDS domain on loopback (rclpy is imported only by
the fixtures, so the core tests, ``make test-core``, run without ROS)."""

from __future__ import annotations

import itertools
import os
import sys
from pathlib import Path

import pytest

# The shared test helpers (node_harness, graph_helpers, synthetic_table, ...) live next to this
# file; the tests, in folders mirroring the package tree (core/<layer>/, ros/), import them by name.
sys.path.insert(0, str(Path(__file__).resolve().parent))

_domains = itertools.count(100 + (os.getpid() % 50) * 2)


@pytest.fixture
def ros_domain(monkeypatch: pytest.MonkeyPatch) -> int:
    """A fresh ROS_DOMAIN_ID for this test (inherited by subprocesses), loopback discovery only."""
    domain = next(_domains) % 200 + 10
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return domain


@pytest.fixture
def rclpy_context(ros_domain: int):
    """An initialised rclpy context on the test's domain; shut down afterwards."""
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros_domain)
    yield ctx
    ctx.try_shutdown()
