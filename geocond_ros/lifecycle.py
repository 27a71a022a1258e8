"""Driving a managed (lifecycle) GeoCond node from outside: ``geocond launch --managed``.

:class:`LifecycleDriver` walks one node through transitions (by default ``configure`` then
``activate``) with the standard ``/<node>/change_state`` service (``lifecycle_msgs/srv/ChangeState``,
transitions by label) and confirms the final state with ``/<node>/get_state``. It never blocks:
the caller spins the executor of ``node`` and calls :meth:`LifecycleDriver.step` in its loop.
``ChangeState`` replies only ``success``; the reason of a failed transition is what the node put on
``/diagnostics`` with it (value ``last_transition_error``, published at once by the node's base,
:mod:`geocond_ros.nodes.base`), which the caller passes in as ``reason``.
"""

from __future__ import annotations

import time
from typing import Any, Callable, Sequence

__all__ = ["LifecycleDriver"]

#: The state each transition leads to when it succeeds.
TARGET = {"configure": "inactive", "activate": "active", "deactivate": "inactive", "cleanup": "unconfigured"}


class LifecycleDriver:
    """Transitions of one managed node; :attr:`done` once finished, :attr:`failure` names what went wrong.

    ``node``: an rclpy node whose executor the caller spins; ``target``: the managed node's name;
    ``timeout``: seconds for the services to appear and for each reply (a configure that loads a
    backbone takes a while); ``reason``: ``() -> str``, the node's last reported transition error."""

    def __init__(self, node: Any, target: str, transitions: Sequence[str] = ("configure", "activate"), *,
                 timeout: float = 60.0, reason: Callable[[], str] = lambda: "", reason_wait: float = 3.0) -> None:
        from lifecycle_msgs.srv import ChangeState, GetState

        self.node, self.target = node, target.strip("/")
        self.todo = list(transitions)
        self.final = TARGET[self.todo[-1]] if self.todo else "active"
        self.timeout, self.reason, self.reason_wait = float(timeout), reason, float(reason_wait)
        self.change = node.create_client(ChangeState, f"/{self.target}/change_state")
        self.get = node.create_client(GetState, f"/{self.target}/get_state")
        self.future: Any = None
        self.since = time.monotonic()
        self.failed_at: float | None = None  # a transition failed; waiting for its reason
        self.done = False
        self.failure = ""  # "<transition> failed: <reason>" when done without success
        self.state = "unconfigured"  # a managed node starts so; a failed transition leaves it where it was

    def _finish(self, failure: str = "") -> None:
        self.done, self.failure = True, failure
        for c in (self.change, self.get):
            self.node.destroy_client(c)

    def step(self) -> None:
        """Advance: send the next request, collect a reply, or give up after ``timeout``."""
        from lifecycle_msgs.msg import Transition
        from lifecycle_msgs.srv import ChangeState, GetState

        if self.done:
            return
        now = time.monotonic()
        if self.failed_at is not None:  # the reason arrives on /diagnostics beside the reply
            why = self.reason()
            if why.startswith(f"{self.todo[0]} failed") or now - self.failed_at > self.reason_wait:
                self._finish(why or f"{self.todo[0]} failed (no reason reported on /diagnostics)")
            return
        if self.future is None:
            if not self.change.service_is_ready() or not self.get.service_is_ready():
                if now - self.since > self.timeout:
                    self._finish(f"no lifecycle services /{self.target}/change_state within {self.timeout:g} s "
                                 "(is the node started with --managed?)")
                return
            if self.todo:
                self.future = self.change.call_async(ChangeState.Request(transition=Transition(label=self.todo[0])))
            else:
                self.future = self.get.call_async(GetState.Request())
            self.since = now
            return
        if not self.future.done():
            if now - self.since > self.timeout:
                what = self.todo[0] if self.todo else "get_state"
                self._finish(f"{what}: no reply within {self.timeout:g} s")
            return
        res, self.future = self.future.result(), None
        if not self.todo:  # the final check
            self.state = res.current_state.label
            self._finish("" if self.state == self.final else f"ended {self.state!r}, not {self.final!r}")
            return
        if res.success:
            self.state = TARGET.get(self.todo.pop(0), self.state)
        else:
            self.failed_at = now
