"""The plumbing every GeoCond node shares, as one base class over an rclpy node class.

:func:`node_base` returns ``GeoCondNode`` (cached per variant), a subclass of
``rclpy.node.Node`` -- or, with ``managed=True``, of ``rclpy.lifecycle.LifecycleNode`` -- whose
constructor, for a subclass with class attributes ``NAME`` (the node name) and ``PARAMETERS``
(a :class:`geocond_ros.nodes.params.Parameters`), does in this order:

1. creates the rclpy node (``context``, ``parameter_overrides``);
2. declares and validates every parameter -> ``self.params`` (``name -> value``;
   :class:`geocond_ros.nodes.ParameterError` for a bad one);
3. ``self.stop``: the :class:`geocond_ros.nodes.StopFlag` given (or a fresh one);
4. ``self.health``: a :class:`geocond_ros.diagnostics.NodeHealth` named after the node, with
   :meth:`hardware_id` and :meth:`health_options`;
5. :meth:`prepare` (the subclass: state that lives as long as the process -- queues, locks,
   counters -- which the work threads of :meth:`serve` use in every lifecycle state);
6. :meth:`configure` (the subclass: validation beyond ranges, model loading, publishers,
   subscriptions, timers) -- plain variant only;
7. publishes ``self.health`` on ``/diagnostics`` every ``diagnostics_period`` seconds;
8. ``self.executor_``: a ``SingleThreadedExecutor`` on ``context`` holding the node;
9. :meth:`on_started` (a hook, e.g. to re-install signal handlers after heavy imports).

:func:`geocond_ros.nodes.run_node` then calls the node's work method (``serve`` -- by default
:meth:`spin_until_stopped` -- ``play``, ``record``) and shuts it down.

**Managed (lifecycle) variant** (issue 18; ``--managed`` / ``-p managed:=true`` of the predictor,
frontend and pose_graph). The node starts *unconfigured*: it serves the standard lifecycle
services (``/<node>/change_state``, ``get_state``, ...) and ``/diagnostics`` (value
``lifecycle_state``; diagnostics run in every state, so a failed configure is visible), but has no
model, publishers or subscriptions, so input is ignored. Subclasses keep their
:meth:`configure` unchanged; the base runs it at the right transition and redirects what it
creates:

* ``configure``: the parameters are read and validated again (a value set while unconfigured,
  e.g. another ``model``, counts), then :meth:`configure` runs; its publishers become lifecycle publishers (inactive:
  they publish nothing until activated), its subscriptions are recorded but not created, its
  timers are created. An exception (a missing / corrupt checkpoint, backbone weights that do not
  load) fails the transition: everything configure created is destroyed, :meth:`release` runs,
  the reason (``configure failed: <exception text>``) is logged, put on ``/diagnostics`` at once
  (level ERROR, value ``last_transition_error``) and the node stays unconfigured and running.
* ``activate``: activates the publishers, then creates the recorded subscriptions.
* ``deactivate``: destroys the subscriptions (nothing new is accepted), then :meth:`drain`
  finishes the work accepted before -- the batch in hand *and* the queued ones are processed
  and published (accepted work is never lost, nothing is held over to the next activate) --,
  then deactivates the publishers (work not finished within 300 s fails the transition: the node
  subscribes again and stays active).
* ``cleanup``: destroys the publishers and timers of configure and :meth:`release` frees the model
  / backbone (``gc.collect()`` after); a later configure loads it again.
* ``shutdown`` (from any state): deactivate and cleanup as needed, then sets the stop flag: the
  work method returns and the process exits 0.
* ``autostart`` (parameter): the node configures and activates itself once started (a failed configure
  leaves it unconfigured, reported as above); its lifecycle services serve later transitions. What
  ``ros2 launch geocond_ros geocond.launch.py managed:=true`` sets, where no supervisor drives them.
Any transition callback that raises fails its transition (never the ``ErrorProcessing`` state)
with the reason reported as above.
"""

from __future__ import annotations

import gc
import sys
import time
from functools import lru_cache
from typing import Any, Callable

__all__ = ["node_base", "wait_idle"]


def wait_idle(lock: Any, idle: Callable[[], bool], timeout: float, what: str) -> None:
    """Poll ``idle()`` under ``lock`` every 10 ms until it holds; ``TimeoutError`` naming ``what``
    after ``timeout`` seconds (a managed node's :meth:`drain`)."""
    deadline = time.monotonic() + timeout
    while True:
        with lock:
            if idle():
                return
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what} not finished within {timeout:g} s")
        time.sleep(0.01)


def _managed_mixin() -> type:
    """The lifecycle half of a managed ``GeoCondNode`` (before ``LifecycleNode`` in the MRO)."""
    from rclpy.lifecycle import TransitionCallbackReturn

    class Managed:
        """Runs ``configure`` / subscriptions / ``drain`` / ``release`` at the lifecycle transitions."""

        MANAGED = True

        # -- what configure creates ---------------------------------------------------------
        def _capturing(self) -> bool:
            return bool(getattr(self, "_capture", False))

        def create_publisher(self, *args: Any, **kwargs: Any) -> Any:
            if not self._capturing():
                return super().create_publisher(*args, **kwargs)  # type: ignore[misc]
            pub = self.create_lifecycle_publisher(*args, **kwargs)  # type: ignore[attr-defined]
            self._owned["publishers"].append(pub)
            return pub

        def create_subscription(self, *args: Any, **kwargs: Any) -> Any:
            if not self._capturing():
                return super().create_subscription(*args, **kwargs)  # type: ignore[misc]
            self._owned["subscription_specs"].append((args, kwargs))  # created at activate
            return None

        def create_timer(self, *args: Any, **kwargs: Any) -> Any:
            timer = super().create_timer(*args, **kwargs)  # type: ignore[misc]
            if self._capturing():
                self._owned["timers"].append(timer)
            return timer

        def _init_managed(self) -> None:
            self._capture = False
            self._owned: dict[str, list[Any]] = {"publishers": [], "subscription_specs": [], "timers": [],
                                                 "subscriptions": []}

        def _unsubscribe(self) -> None:
            for sub in self._owned["subscriptions"]:
                self.destroy_subscription(sub)  # type: ignore[attr-defined]
            self._owned["subscriptions"] = []

        def _teardown(self) -> None:
            """Destroy what configure created and free the model (cleanup, a failed configure)."""
            self._unsubscribe()
            for pub in self._owned["publishers"]:
                self.destroy_lifecycle_publisher(pub)  # type: ignore[attr-defined]
            for timer in self._owned["timers"]:
                self.destroy_timer(timer)  # type: ignore[attr-defined]
            self._init_managed()
            self.release()  # type: ignore[attr-defined]
            gc.collect()

        # -- reporting ----------------------------------------------------------------------
        def _report(self, state: str, error: str = "") -> None:
            h = self.health  # type: ignore[attr-defined]
            h.set_value("lifecycle_state", state)
            if error:
                h.set_value("last_transition_error", error)
                h.set_error(error)
                self.get_logger().error(error)  # type: ignore[attr-defined]
                self.error(error)  # type: ignore[attr-defined]
            else:
                h.clear_error()
            pub = getattr(self, "_diagnostics_pub", None)
            if pub is not None:  # at once: a supervisor reads the reason with the failed transition
                pub.publish(h.diagnostic_array(self.get_clock().now().to_msg(), mark=False))  # type: ignore[attr-defined]

        def _transition(self, name: str, step: Callable[[], Any], ok: str, failed: str) -> Any:
            try:
                step()
            except Exception as exc:  # noqa: BLE001 - a failed transition is reported, never raised
                self._report(failed, f"{name} failed: {exc}" if str(exc) else f"{name} failed: {type(exc).__name__}")
                return TransitionCallbackReturn.FAILURE
            finally:
                self.stop.reinstall()  # type: ignore[attr-defined]  # a model's imports (pycolmap -> glog) take SIGTERM
            self._report(ok)
            return TransitionCallbackReturn.SUCCESS

        @staticmethod
        def _check(ret: Any, what: str) -> None:
            if ret != TransitionCallbackReturn.SUCCESS:
                raise RuntimeError(f"{what} returned {ret.name}")

        # -- transitions --------------------------------------------------------------------
        def _configure(self) -> None:
            # parameters set while unconfigured (ros2 param set) count: read and validated again
            self.params = self.PARAMETERS.read(self)  # type: ignore[attr-defined]
            self._capture = True
            try:
                self.configure()  # type: ignore[attr-defined]
            except BaseException:
                self._capture = False
                self._teardown()
                raise
            self._capture = False

        def _subscribe(self) -> None:
            for args, kwargs in self._owned["subscription_specs"]:
                self._owned["subscriptions"].append(self.create_subscription(*args, **kwargs))

        def _activate(self, state: Any) -> None:
            self._check(super().on_activate(state), "activating the publishers")  # type: ignore[misc]
            try:
                self._subscribe()
            except BaseException:
                self._unsubscribe()
                super().on_deactivate(state)  # type: ignore[misc]
                raise

        def _deactivate(self, state: Any) -> None:
            self._unsubscribe()  # nothing new is accepted from here on
            try:
                self.drain()  # type: ignore[attr-defined]  # what was accepted is published
            except BaseException:
                self._subscribe()  # the transition fails: the node stays active, as it was
                raise
            self._check(super().on_deactivate(state), "deactivating the publishers")  # type: ignore[misc]

        def on_configure(self, state: Any) -> Any:
            return self._transition("configure", self._configure, "inactive", "unconfigured")

        def on_activate(self, state: Any) -> Any:
            return self._transition("activate", lambda: self._activate(state), "active", "inactive")

        def on_deactivate(self, state: Any) -> Any:
            return self._transition("deactivate", lambda: self._deactivate(state), "inactive", "active")

        def on_cleanup(self, state: Any) -> Any:
            return self._transition("cleanup", self._teardown, "unconfigured", "inactive")

        def on_shutdown(self, state: Any) -> Any:
            def step() -> None:
                try:
                    if state.label == "active":
                        self._deactivate(state)
                    if state.label in ("active", "inactive"):
                        self._teardown()
                finally:
                    self.stop.set()  # type: ignore[attr-defined]  # the work method returns, exit 0

            return self._transition("shutdown", step, "finalized", "finalized")

        def on_error(self, state: Any) -> Any:
            self._teardown()
            self._report("unconfigured")
            return TransitionCallbackReturn.SUCCESS

    return Managed


def _make_base(ros_node: type, managed: bool = False) -> type:
    """``GeoCondNode`` over the rclpy node class ``ros_node`` (``managed``: a ``LifecycleNode``,
    with the transitions of the module docstring)."""
    from rclpy.executors import SingleThreadedExecutor

    from geocond_ros.diagnostics import NodeHealth, attach_diagnostics
    from geocond_ros.nodes import StopFlag

    bases = (_managed_mixin(), ros_node) if managed else (ros_node,)

    class GeoCondNode(*bases):  # type: ignore[misc, valid-type]
        """A GeoCond node: parameters from ``PARAMETERS``, stop flag, health, diagnostics, executor."""

        NAME: str = ""
        PARAMETERS: Any = None
        MANAGED: bool = managed

        def __init__(self, context: Any, parameter_overrides: list | None = None, stop: Any = None) -> None:
            if not self.NAME or self.PARAMETERS is None:
                raise TypeError(f"{type(self).__name__}: a GeoCond node class needs NAME and PARAMETERS")
            super().__init__(self.NAME, context=context, parameter_overrides=parameter_overrides or [])
            self.params: dict[str, Any] = self.PARAMETERS.declare(self)
            self.stop = stop if stop is not None else StopFlag()
            self.health = NodeHealth(self.get_fully_qualified_name(), self.hardware_id(), **self.health_options())
            self.prepare()
            if self.MANAGED:
                self._init_managed()
                self.health.set_value("lifecycle_state", "unconfigured")
            else:
                self.configure()
            self._diagnostics_pub, _ = attach_diagnostics(self, self.health, float(self.params["diagnostics_period"]))
            self.executor_ = SingleThreadedExecutor(context=context)
            self.executor_.add_node(self)
            self.on_started()
            self.autostarted = self.autostart() if self.MANAGED and self.params.get("autostart") else ""

        def autostart(self) -> str:
            """Managed: configure, then activate if that succeeded (the ``autostart`` parameter); returns the
            state reached (a failure is reported as for any transition and leaves the node where it stopped)."""
            from rclpy.lifecycle import TransitionCallbackReturn

            if self.trigger_configure() != TransitionCallbackReturn.SUCCESS:  # type: ignore[attr-defined]
                return "unconfigured"
            if self.trigger_activate() != TransitionCallbackReturn.SUCCESS:  # type: ignore[attr-defined]
                return "inactive"
            return "active"

        # -- hooks -------------------------------------------------------------------------
        def hardware_id(self) -> str:
            """The ``hardware_id`` of the node's diagnostics (``self.params`` is set)."""
            return "cpu"

        def health_options(self) -> dict[str, Any]:
            """Keyword arguments of :class:`geocond_ros.diagnostics.NodeHealth` (e.g. ``stale_after_s``)."""
            return {}

        def prepare(self) -> None:
            """Create the state of the whole process (queues, locks): runs before :meth:`configure`."""

        def configure(self) -> None:
            """Validate what ranges cannot, create publishers, subscriptions and timers."""

        def drain(self) -> None:
            """Managed: finish the work accepted so far (its outputs published); subscriptions are gone."""

        def release(self) -> None:
            """Managed: drop what :meth:`configure` loaded (model, backbone) -- cleanup, failed configure."""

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
def node_base(managed: bool = False) -> type:
    """The ``GeoCondNode`` base class over ``rclpy.node.Node``, or with ``managed`` over
    ``rclpy.lifecycle.LifecycleNode`` (imports rclpy on first call)."""
    if managed:
        from rclpy.lifecycle import LifecycleNode

        return _make_base(LifecycleNode, managed=True)
    from rclpy.node import Node

    return _make_base(Node)
