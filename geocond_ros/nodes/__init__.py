"""GeoCond-ROS nodes, and the plumbing their entry points share.

Every node class derives from :func:`geocond_ros.nodes.base.node_base` (parameters, stop flag,
health, diagnostics, executor) and declares its parameters once, as a
:class:`geocond_ros.nodes.params.Parameters` (rclpy declarations, validation and flags derive
from it). Every node module exposes ``main(argv=None) -> int`` (``python -m geocond_ros.nodes.<name>``):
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
import math
import signal
import sys
import threading
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

__all__ = ["StopFlag", "init_context", "declare", "Limit", "ParameterError",
           "overrides_from_args", "msg_class", "add_ros_args", "run_node"]

from dataclasses import dataclass

from geocond_core.errors import InputError


class ParameterError(InputError):
    """A node parameter of the wrong type or out of range; the message starts with its name."""


@dataclass(frozen=True)
class Limit:
    """The valid values of one parameter: ``lo <= v <= hi`` (``lo_open`` / ``hi_open``: strict),
    ``finite`` (NaN is always refused; ``finite=False`` allows +-inf), or one of ``choices``."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    finite: bool = True
    choices: tuple[str, ...] | None = None

    def describe(self) -> str:
        if self.choices is not None:
            return "one of " + ", ".join(self.choices)
        parts = []
        if self.lo is not None:
            parts.append(f"{'>' if self.lo_open else '>='} {self.lo:g}")
        if self.hi is not None:
            parts.append(f"{'<' if self.hi_open else '<='} {self.hi:g}")
        return " and ".join(parts) if parts else ("finite" if self.finite else "a number")

    def check(self, name: str, value: Any) -> None:
        """Raise :class:`ParameterError` unless ``value`` is valid."""
        if self.choices is not None:
            if value not in self.choices:
                raise ParameterError(f"{name}: must be {self.describe()}, got {value!r}")
            return
        v = float(value)
        ok = v == v and (not self.finite or math.isfinite(v))
        if ok and self.lo is not None:
            ok = v > self.lo if self.lo_open else v >= self.lo
        if ok and self.hi is not None:
            ok = v < self.hi if self.hi_open else v <= self.hi
        if not ok:
            kind = "an integer" if isinstance(value, int) else "a number"
            raise ParameterError(f"{name}: must be {kind} {self.describe()}, got {value!r}")


#: Boolean spellings a YAML reader (ROS's ``-p name:=value`` and params files) turns into booleans.
_YAML_TRUE = ("true", "on", "yes")
_YAML_FALSE = ("false", "off", "no")


def coerce_parameter(name: str, value: Any, default: Any, limit: Limit | None = None) -> Any:
    """``value`` as the type of ``default``, accepting what a user naturally types.

    * a float parameter takes an integer (``gate_threshold:=1``);
    * an integer parameter takes an integral float (``queue_size:=4.0``);
    * a boolean parameter takes 0 / 1 and the strings true / false / on / off / yes / no;
    * a string parameter with ``choices`` takes the boolean YAML makes of an unquoted
      ``off`` / ``on`` / ``yes`` / ``no`` / ``true`` / ``false`` when one of the choices is spelt
      so (``refinement:=off``); any string parameter takes a number (its decimal text);
    * a string-list parameter takes a list of numbers.
    Anything else raises :class:`ParameterError` naming the parameter and the expected type.
    """
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
        if isinstance(value, int) and value in (0, 1):
            return bool(value)
        if isinstance(value, str) and value.lower() in _YAML_TRUE + _YAML_FALSE:
            return value.lower() in _YAML_TRUE
        raise ParameterError(f"{name}: must be a boolean (true / false), got {value!r}")
    if isinstance(default, int):
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and math.isfinite(value) and value == int(value):
            return int(value)
        raise ParameterError(f"{name}: must be an integer, got {value!r}")
    if isinstance(default, float):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise ParameterError(f"{name}: must be a number, got {value!r}")
    if isinstance(default, str):
        if isinstance(value, bool):
            spellings = _YAML_TRUE if value else _YAML_FALSE
            if limit is not None and limit.choices is not None:
                for word in spellings:
                    if word in limit.choices:
                        return word
            raise ParameterError(f"{name}: got the boolean {str(value).lower()} (YAML reads unquoted "
                                 f"{' / '.join(spellings)} as a boolean); quote the text: {name}:=\"'text'\"")
        if isinstance(value, (int, float)):
            return str(value)
        if isinstance(value, str):
            return value
        raise ParameterError(f"{name}: must be a string, got {value!r}")
    if isinstance(default, list):
        if isinstance(value, (list, tuple)) and all(isinstance(v, (str, int, float)) and not isinstance(v, bool)
                                                    for v in value):
            return [str(v) for v in value]
        raise ParameterError(f"{name}: must be a list of strings, got {value!r}")
    return value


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
    """A fresh, initialised rclpy ``Context`` (domain from ``ROS_DOMAIN_ID``), no signal handlers.

    Runs the environment's check first (:func:`geocond_ros.envcheck.check_ros_start`, the pins once
    per process): :class:`geocond_ros.envcheck.EnvironmentMismatch` names every violated pin."""
    from geocond_ros.envcheck import check_ros_start

    check_ros_start()
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    ctx = Context()
    args = [name] + (["--ros-args", *ros_args] if ros_args else [])
    rclpy.init(args=args, context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    return ctx


def declare(node: Any, name: str, default: Any, description: str, *, read_only: bool = False,
            limit: Limit | None = None) -> Any:
    """Declare a described parameter and return its value; ``[]`` defaults are string arrays.

    A value of another type than the default's (``refinement:=off`` read as a boolean,
    ``gate_threshold:=1`` as an integer) is coerced (:func:`coerce_parameter`) and the parameter
    re-declared with the coerced value, so it keeps its static type; ``limit`` is then checked.
    Raises :class:`ParameterError` for a value that cannot be coerced or is out of range."""
    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy.exceptions import InvalidParameterTypeException, ParameterUninitializedException
    from rclpy.parameter import Parameter

    desc = ParameterDescriptor(description=description, read_only=read_only)
    try:
        if isinstance(default, list) and not default:
            node.declare_parameter(name, Parameter.Type.STRING_ARRAY, desc)
            try:
                value: Any = list(node.get_parameter(name).value)
            except ParameterUninitializedException:
                value = []
        else:
            value = node.declare_parameter(name, default, desc).value
            value = list(value) if isinstance(value, (list, tuple)) else value
    except InvalidParameterTypeException:
        loose = ParameterDescriptor(description=description, dynamic_typing=True)
        raw = node.declare_parameter(name, default if default != [] else None, loose).value
        raw = list(raw) if isinstance(raw, (list, tuple)) else raw
        value = coerce_parameter(name, raw, default, limit)
        node.undeclare_parameter(name)
        static = ParameterDescriptor(description=description, read_only=read_only)
        if isinstance(value, list) and not value:
            node.declare_parameter(name, Parameter.Type.STRING_ARRAY, static)
        else:
            node.declare_parameter(name, value, static, ignore_override=True)
    if limit is not None:
        limit.check(name, value)
    return value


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


def _managed(ctx: Any, name: str, args: argparse.Namespace) -> bool:
    """Whether the node is to start managed: ``--managed``, else its ``managed`` parameter as
    ``-p`` / the params file give it (read on a short-lived node of the same name, only when the ROS
    arguments or a params file mention ``managed``)."""
    if getattr(args, "managed", None) is not None:
        return bool(args.managed)
    ros_args = list(getattr(args, "ros_args", None) or [])
    files = [ros_args[k + 1] for k, a in enumerate(ros_args[:-1]) if a == "--params-file"]
    mentions = [a for a in ros_args if "managed" in a] + [f for f in files if "managed" in _read_text(f)]
    if not mentions:  # the plain start as always: no node is created to ask
        return False
    from rclpy.node import Node

    probe = Node(name, context=ctx)
    try:
        return bool(declare(probe, "managed", False, "lifecycle (managed) node"))
    finally:
        probe.destroy_node()


def _read_text(path: str) -> str:
    try:
        return Path(path).read_text(encoding="utf-8", errors="replace")
    except OSError:
        return ""  # rcl reports an unreadable params file itself


def run_node(name: str, node_class: type | Callable[[], type], args: argparse.Namespace,
             cli_params: Mapping[str, str], *,
             work: str = "serve", start_errors: tuple[type[BaseException], ...] = (),
             ready: Any = None) -> int:
    """The lifecycle every node process shares; returns its exit status.

    Runs the environment's check (a violated pin, or no importable rclpy, prints one line
    ``<name>: error: ...`` naming each and exits 2, before rclpy is imported), installs the :class:`StopFlag`, creates the rclpy context (``--ros-args`` of ``args``), builds
    ``node_class(context, overrides, stop)`` (when ``cli_params`` has ``managed`` and the node is
    to start managed -- ``--managed`` or ``-p managed:=true`` --, ``node_class`` is the function that
    builds the class and is called as ``node_class(managed=True)``) — an exception in ``start_errors`` (bad parameters, a
    refused checkpoint) prints ``<name>: error: ...`` and exits 2 —, prints ``<name>: ready, ...``
    when ``ready(node)`` gives a text (``node_class`` may be the function that builds the class:
    it is called after the check, so nothing imports rclpy before it), runs ``node.<work>()`` and always shuts down cleanly
    (``node.close()`` if it has one, executor, node, context, signal handlers).
    """
    from geocond_ros.envcheck import EnvironmentMismatch, check_ros_start, one_line

    try:
        check_ros_start()
    except EnvironmentMismatch as exc:
        print(f"{name}: error: {one_line(exc)}", file=sys.stderr, flush=True)
        return 2
    stop = StopFlag().install()
    ctx = node = None
    try:
        ctx = init_context(name, args.ros_args)
        try:
            if not isinstance(node_class, type):
                node_class = node_class(managed=True) if "managed" in cli_params and _managed(ctx, name, args) \
                    else node_class()
                stop.reinstall()  # the class's imports may have replaced the handlers (pycolmap -> glog)
            node = node_class(ctx, overrides_from_args(args, cli_params), stop)
        except (ParameterError, *start_errors) as exc:
            print(f"{name}: error: {exc}", file=sys.stderr, flush=True)
            return 2
        if getattr(node, "MANAGED", False) and getattr(node, "autostarted", ""):
            print(f"{name}: ready, managed, autostart: {node.autostarted}", flush=True)
        elif getattr(node, "MANAGED", False):
            print(f"{name}: ready, managed: unconfigured until {node.get_fully_qualified_name()}/change_state "
                  "configures it", flush=True)
        elif ready is not None:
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
