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

# Domains 10..209, split between pytest-xdist workers (``make test`` runs two) so that two tests
# running at once never share one; each process starts at a pid-dependent point of its share.
_WORKER = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw") or 0)
_SHARE = 200 // max(1, int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))
_domains = itertools.count(os.getpid() % _SHARE)


def _fresh_domain() -> int:
    return 10 + _WORKER * _SHARE + next(_domains) % _SHARE


def _enter_domain(monkeypatch: pytest.MonkeyPatch) -> int:
    domain = _fresh_domain()
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return domain


@pytest.fixture
def ros_domain(monkeypatch: pytest.MonkeyPatch) -> int:
    """A fresh ROS_DOMAIN_ID for this test (inherited by subprocesses), loopback discovery only."""
    return _enter_domain(monkeypatch)


@pytest.fixture(scope="module")
def module_ros_domain():
    """As ``ros_domain``, for a module-scoped fixture: one domain for the module's tests."""
    with pytest.MonkeyPatch.context() as mp:
        yield _enter_domain(mp)


@pytest.fixture
def rclpy_context(ros_domain: int):
    """An initialised rclpy context on the test's domain; shut down afterwards."""
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros_domain)
    yield ctx
    ctx.try_shutdown()
