"""The plumbing every GeoCond node shares, as one base class over an rclpy node class.

:func:`node_base` returns ``GeoCondNode`` (cached), a subclass of ``rclpy.node.Node`` whose
constructor, for a subclass with class attributes ``NAME`` (the node name) and ``PARAMETERS``
(a :class:`geocond_ros.nodes.params.Parameters`), does in this order:

1. creates the rclpy node (``context``, ``parameter_overrides``);
2. declares and validates every parameter -> ``self.params`` (``name -> value``;
   :class:`geocond_ros.nodes.ParameterError` for a bad one);
3. ``self.stop``: the :class:`geocond_ros.nodes.StopFlag` given (or a fresh one);
4. ``self.health``: a :class:`geocond_ros.diagnostics.NodeHealth` named after the node, with
   :meth:`hardware_id` and :meth:`health_options`;
5. :meth:`configure` (the subclass: validation beyond ranges, publishers, subscriptions, timers);
6. publishes ``self.health`` on ``/diagnostics`` every ``diagnostics_period`` seconds;
7. ``self.executor_``: a ``SingleThreadedExecutor`` on ``context`` holding the node;
8. :meth:`on_started` (a hook, e.g. to re-install signal handlers after heavy imports).

:func:`geocond_ros.nodes.run_node` then calls the node's work method (``serve`` -- by default
:meth:`spin_until_stopped` -- ``play``, ``record``) and shuts it down.

Lifecycle nodes (issue 18): steps 1-4 are construction and 5-6 are what ``on_configure`` does in
a managed node, so a lifecycle variant is ``_make_base(rclpy.lifecycle.LifecycleNode)`` with step
5-6 moved into ``on_configure`` (and publishers created as lifecycle publishers); subclasses keep
their :meth:`configure` unchanged. Only the plain variant exists now.
"""

from __future__ import annotations

import sys
from functools import lru_cache
from typing import Any

__all__ = ["node_base"]


def _make_base(ros_node: type) -> type:
    """``GeoCondNode`` over the rclpy node class ``ros_node``."""
    from rclpy.executors import SingleThreadedExecutor

    from geocond_ros.diagnostics import NodeHealth, attach_diagnostics
    from geocond_ros.nodes import StopFlag

    class GeoCondNode(ros_node):  # type: ignore[misc, valid-type]
        """A GeoCond node: parameters from ``PARAMETERS``, stop flag, health, diagnostics, executor."""

        NAME: str = ""
        PARAMETERS: Any = None

        def __init__(self, context: Any, parameter_overrides: list | None = None, stop: Any = None) -> None:
            if not self.NAME or self.PARAMETERS is None:
                raise TypeError(f"{type(self).__name__}: a GeoCond node class needs NAME and PARAMETERS")
            super().__init__(self.NAME, context=context, parameter_overrides=parameter_overrides or [])
            self.params: dict[str, Any] = self.PARAMETERS.declare(self)
            self.stop = stop if stop is not None else StopFlag()
            self.health = NodeHealth(self.get_fully_qualified_name(), self.hardware_id(), **self.health_options())
            self.configure()
            attach_diagnostics(self, self.health, float(self.params["diagnostics_period"]))
            self.executor_ = SingleThreadedExecutor(context=context)
            self.executor_.add_node(self)
            self.on_started()

        # -- hooks -------------------------------------------------------------------------
        def hardware_id(self) -> str:
            """The ``hardware_id`` of the node's diagnostics (``self.params`` is set)."""
            return "cpu"

        def health_options(self) -> dict[str, Any]:
            """Keyword arguments of :class:`geocond_ros.diagnostics.NodeHealth` (e.g. ``stale_after_s``)."""
            return {}

        def configure(self) -> None:
            """Validate what ranges cannot, create publishers, subscriptions and timers."""

        def on_started(self) -> None:
            """Called once the executor holds the node."""

        # -- shared helpers ----------------------------------------------------------------
        def error(self, text: str) -> None:
            """``<name>: error: <text>`` on stderr (the convention of every node's start-up errors)."""
            print(f"{self.NAME}: error: {text}", file=sys.stderr, flush=True)

        def spin_until_stopped(self, timeout_sec: float = 0.1) -> int:
            """Serve callbacks until the stop flag is set; returns 0."""
            while not self.stop:
                self.executor_.spin_once(timeout_sec=timeout_sec)
            return 0

    return GeoCondNode


@lru_cache(maxsize=None)
def node_base() -> type:
    """The ``GeoCondNode`` base class over ``rclpy.node.Node`` (imports rclpy on first call)."""
    from rclpy.node import Node

    return _make_base(Node)
