"""GeoCond-ROS nodes, and the plumbing their entry points share.

Every node module exposes ``main(argv=None) -> int`` (``python -m geocond_ros.nodes.<name>``):
command-line flags (argparse) become parameter overrides, ``--ros-args ...`` goes to rclpy
(``-p name:=value``, ``--params-file config/x.yaml``, ``-r old:=new``). Precedence: explicit
command-line flag > ``--ros-args`` / params file > the declared default.

Shutdown: :func:`init_context` installs no rclpy signal handlers; :class:`StopFlag` turns
SIGINT / SIGTERM into a flag the node's loop polls, so a node finishes its work (a recorder
closes its bag, a player waits for acknowledgements) and exits with ``128 + signal``.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading
from typing import Any, Iterable, Mapping, Sequence

__all__ = ["StopFlag", "init_context", "declare", "overrides_from_args", "msg_class", "add_ros_args", "run_node"]


def _preload_signal_thieves() -> None:
    """Import pycolmap (when installed) before our handlers go in: its import installs glog's
    failure-signal handler for SIGTERM at the C level (a stack trace, then death), which would
    silently replace a handler installed earlier -- e.g. when a node's first bundle adjustment
    imports it lazily. Imported first, it is overridden by :meth:`StopFlag.install` (~0.1 s)."""
    import importlib.util

    if "pycolmap" not in sys.modules and importlib.util.find_spec("pycolmap") is not None:
        try:
            importlib.import_module("pycolmap")
        except Exception:  # noqa: BLE001 - a broken optional package must not stop a node
            pass


class StopFlag:
    """Set by SIGINT / SIGTERM once :meth:`install` ran (main thread only); poll with ``bool(flag)``."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    def install(self, signals: Iterable[int] = (signal.SIGINT, signal.SIGTERM)) -> "StopFlag":
        if threading.current_thread() is threading.main_thread():
            _preload_signal_thieves()
            for s in signals:
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def reinstall(self) -> None:
        """Put this flag's handlers back at the C level (main thread only).

        ``import pycolmap`` installs glog's failure-signal handler for SIGTERM (it prints a stack
        trace and kills the process) behind Python's back; call this after such an import."""
        if threading.current_thread() is threading.main_thread():
            for s in self._previous:
                signal.signal(s, self._handle)

    def restore(self) -> None:
        """Put the previous handlers back."""
        for s, h in self._previous.items():
            signal.signal(s, h)
        self._previous.clear()

    def _handle(self, signum: int, _frame: Any) -> None:
        self.set(signum)

    def set(self, signum: int | None = None) -> None:
        if self.signum is None:
            self.signum = signum
        self._event.set()

    def wait(self, timeout: float) -> bool:
        return self._event.wait(timeout)

    def __bool__(self) -> bool:
        return self._event.is_set()

    @property
    def exit_code(self) -> int:
        """``128 + signum`` after a signal (130 SIGINT, 143 SIGTERM), else 0."""
        return 128 + self.signum if self.signum else 0


def init_context(name: str, ros_args: Sequence[str] | None = None) -> Any:
    """A fresh, initialised rclpy ``Context`` (domain from ``ROS_DOMAIN_ID``), no signal handlers."""
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    ctx = Context()
    args = [name] + (["--ros-args", *ros_args] if ros_args else [])
    rclpy.init(args=args, context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    return ctx


def declare(node: Any, name: str, default: Any, description: str, *, read_only: bool = False) -> Any:
    """Declare a described parameter and return its value; ``[]`` defaults are string arrays."""
    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy.exceptions import ParameterUninitializedException
    from rclpy.parameter import Parameter

    desc = ParameterDescriptor(description=description, read_only=read_only)
    if isinstance(default, list) and not default:
        node.declare_parameter(name, Parameter.Type.STRING_ARRAY, desc)
        try:
            return list(node.get_parameter(name).value)
        except ParameterUninitializedException:
            return []
    value = node.declare_parameter(name, default, desc).value
    return list(value) if isinstance(value, (list, tuple)) else value


def overrides_from_args(args: argparse.Namespace, names: Mapping[str, str]) -> list[Any]:
    """``rclpy.parameter.Parameter`` overrides for the flags given (``dest -> parameter name``;
    a flag left at ``None`` or ``[]`` is not an override)."""
    from rclpy.parameter import Parameter

    out = []
    for dest, pname in names.items():
        v = getattr(args, dest, None)
        if v is None or (isinstance(v, list) and not v):
            continue
        out.append(Parameter(pname, value=[str(x) for x in v] if isinstance(v, list) else v))
    return out


def msg_class(msgtype: str) -> type:
    """``pkg/msg/Name`` (or ``pkg/Name``) -> the rclpy message class; ``ImportError`` if unknown."""
    parts = msgtype.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise ImportError(f"message type {msgtype!r} is not of the form pkg/msg/Name")
    pkg, kind, name = parts
    try:
        cls = getattr(importlib.import_module(f"{pkg}.{kind}"), name)
    except (ImportError, AttributeError) as exc:
        raise ImportError(f"message type {msgtype!r} is not importable here ({exc})") from None
    return cls


def add_ros_args(parser: argparse.ArgumentParser) -> None:
    """``--ros-args ...``: everything after it goes to rclpy (must come last)."""
    parser.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER, default=None,
                        help="ROS arguments for rclpy, e.g. --ros-args -p rate:=2.0 --params-file C.yaml "
                             "(must come last)")


def run_node(name: str, node_class: type, args: argparse.Namespace, cli_params: Mapping[str, str], *,
             work: str = "serve", start_errors: tuple[type[BaseException], ...] = (),
             ready: Any = None) -> int:
    """The lifecycle every node process shares; returns its exit status.

    Installs the :class:`StopFlag`, creates the rclpy context (``--ros-args`` of ``args``), builds
    ``node_class(context, overrides, stop)`` — an exception in ``start_errors`` (bad parameters, a
    refused checkpoint) prints ``<name>: error: ...`` and exits 2 —, prints ``<name>: ready, ...``
    when ``ready(node)`` gives a text, runs ``node.<work>()`` and always shuts down cleanly
    (``node.close()`` if it has one, executor, node, context, signal handlers).
    """
    import sys

    stop = StopFlag().install()
    ctx = node = None
    try:
        ctx = init_context(name, args.ros_args)
        try:
            node = node_class(ctx, overrides_from_args(args, cli_params), stop)
        except start_errors as exc:
            print(f"{name}: error: {exc}", file=sys.stderr, flush=True)
            return 2
        if ready is not None:
            print(f"{name}: ready, {ready(node)}", flush=True)
        return int(getattr(node, work)())
    finally:
        if node is not None:
            if hasattr(node, "close"):
                node.close()
            node.executor_.shutdown()
            node.destroy_node()
        if ctx is not None:
            ctx.try_shutdown()
        stop.restore()
