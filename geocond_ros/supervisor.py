"""``geocond launch``: run the GeoCond node graph as supervised processes (no ``launch`` package needed).

Usage::

    geocond launch [--bag B [--loop]] [--config C] [--record OUT] [--no-frontend] [--managed] [--assessor] [--rate R]
                   [--exit-when-done] [--max-restarts N] [--stop-timeout S] [--log-dir DIR] [--dry-run]
    python -m geocond_ros.supervisor ...            (the same)

**The graph** is described once, as a list of :class:`~geocond_ros.node_graph.NodeSpec` built by
:func:`~geocond_ros.node_graph.build_graph` (:mod:`geocond_ros.node_graph`; its names are
re-exported here); ``launch/geocond.launch.py`` and ``launch/geocond_bag.launch.py`` turn the same
list into ``launch_ros`` nodes (``to_launch_nodes``) on a real ROS 2 install. Modes:

* live camera (no ``--bag``): ``batcher`` -> ``frontend`` -> ``predictor`` -> ``pose_graph``;
* ``--bag`` with ``/geocond/image_batch`` and precomputed ``/geocond/backbone_output``:
  ``predictor``, ``pose_graph`` and ``bag_player`` (no front-end);
* ``--bag`` with image batches only: the ``frontend`` is added; a bag of raw
  ``sensor_msgs/Image`` (+ ``CameraInfo``) topics also gets a ``batcher`` on that topic;
* ``--no-frontend`` leaves the front-end out in every mode (outputs come from elsewhere);
* ``--record OUT`` adds a ``recorder`` of :data:`RECORD_TOPICS` into the new bag ``OUT``; ``--assessor``
  the ``assessor`` (the ``/geocond/assess_edges`` service).

Each node runs as ``python -m geocond_ros.nodes.<name> [flags] --ros-args --params-file C
[-p name:=value ...]`` in its own process group (a terminal's Ctrl-C reaches the supervisor only,
which then stops the nodes in order).

**Supervision.** A node that exits while the graph runs is restarted after a backoff
(``backoff * 2^k`` seconds, at most ``backoff_max``), at most ``max_restarts`` times per node;
restarts are counted and shown. Not restarted: exit status 2 (bad parameters: a restart cannot
help), the bag player (one-shot: its exit 0 means "bag finished"; replaying again would duplicate
batches), and nodes whose restarts are used up (state ``FAILED``). A restarted recorder writes a
new bag ``OUT.restartN`` (the first one stays closed up to its last flush); ``pose_graph`` runs
with a journal in the log folder, so a restarted one restores its accepted edges.

**Managed** (``--managed``): frontend, predictor and pose_graph start as lifecycle nodes and the
supervisor configures and activates each (``/<node>/change_state``, checked with ``get_state``:
:class:`geocond_ros.lifecycle.LifecycleDriver`); a node is up once active. A failed transition is
reported as ``<node>: configure failed: <reason>`` (the reason from the node's ``/diagnostics``);
that node stays running unconfigured, is marked FAILED (exit status 1) and the graph runs on.

**Start order.** Every node but the player starts at once; the player starts when each of them
has published on ``/diagnostics`` (they are up and subscribed) or after ``ready_timeout``; it also
waits for a subscriber on the topics the graph consumes (``--wait-for-subscribers 1``).

**Stop.** SIGINT / SIGTERM to the supervisor are forwarded (same signal) group by group -- first
the player, then the processing nodes, then the recorder (so it drains what the others sent and
closes its bag) -- each group waited for up to ``stop_timeout`` seconds, then killed (SIGKILL).
With ``--exit-when-done`` the graph is stopped (SIGTERM, same order) once the player has finished
and the outputs are drained: every other node has reported unchanged counters on
``/diagnostics`` for ``drain_quiet`` seconds after the player's exit, with no work in hand (a
status value ``queued`` or ``pending`` > 0 counts as a change), at most ``drain_timeout``.

**Status.** A one-line status (node state, received/published counts and level from
``/diagnostics``, restarts) is redrawn in place on a terminal, or printed when it changes
otherwise; node output is forwarded line by line with a ``[name]`` prefix and also written to
``<log-dir>/<name>.log``.

Exit status: 0 graph finished (``--exit-when-done``) and stopped cleanly; 1 a node failed, the
player failed, or a node had to be killed at shutdown; 2 bad arguments; 130 / 143 stopped by
SIGINT / SIGTERM with every node exiting cleanly.

Caveat: nodes run in their own process groups; if the supervisor itself is killed with SIGKILL
they keep running (stop them by pid; they are listed at start-up and in the logs).
"""

from __future__ import annotations

import argparse
import math
import os
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence, TextIO

from geocond_ros.node_graph import (BACKBONE_OUTPUT, DEFAULT_CONFIG, RECORD_TOPICS, NodeSpec,  # noqa: F401 - re-exported
                                    bag_topic_types, build_graph, ros_value, to_launch_nodes)
__all__ = ["DEFAULT_CONFIG", "RECORD_TOPICS", "NodeSpec", "build_graph", "bag_topic_types", "Supervisor",
           "to_launch_nodes", "add_arguments", "run", "main"]

CLEAN_EXITS = (0, 130, 143)
"""Exit statuses of a node that stopped cleanly after SIGINT / SIGTERM."""


# --------------------------------------------------------------------------- supervision
@dataclass
class _Child:
    spec: NodeSpec
    proc: subprocess.Popen | None = None
    state: str = "waiting"  # waiting, starting, up, backoff, done, FAILED, stopped
    attempt: int = 0
    restarts: int = 0
    started_at: float = 0.0
    restart_at: float = 0.0
    returncode: int | None = None
    reader: threading.Thread | None = None
    tail: deque = field(default_factory=lambda: deque(maxlen=20))
    counts: tuple[int, int, int, int] | None = None  # received, published, rejected, dropped
    counts_since: float = 0.0
    last_report: float | None = None
    level: int = 0
    driver: Any = None  # managed: the LifecycleDriver configuring and activating it
    values: dict = field(default_factory=dict)  # its last /diagnostics values

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


def _describe_exit(rc: int | None) -> str:
    if rc is None:
        return "running"
    if rc < 0:
        try:
            return f"signal {signal.Signals(-rc).name}"
        except ValueError:
            return f"signal {-rc}"
    return f"exit {rc}"


class _DiagnosticsMonitor:
    """A small rclpy node of the supervisor that listens to ``/diagnostics``."""

    def __init__(self, on_status: Callable[[str, int, dict[str, str]], None]) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node

        from geocond_ros.nodes import init_context
        from geocond_ros.qos import diagnostics_qos

        self.ctx = init_context("geocond_supervisor")
        self.node = Node("geocond_supervisor", context=self.ctx)

        def cb(msg: Any) -> None:
            for st in msg.status:
                level = st.level[0] if isinstance(st.level, (bytes, bytearray)) else int(st.level)
                on_status(st.name, int(level), {kv.key: kv.value for kv in st.values})

        self.node.create_subscription(DiagnosticArray, "/diagnostics", cb, diagnostics_qos())
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)

    def spin(self, timeout: float) -> None:
        self.executor.spin_once(timeout_sec=timeout)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.ctx.try_shutdown()


class Supervisor:
    """Runs ``specs`` as child processes until stopped (see module docstring); :meth:`run` -> exit status."""

    def __init__(self, specs: Sequence[NodeSpec], *, config: str | Path | None = None, max_restarts: int = 3,
                 backoff: float = 0.5, backoff_max: float = 8.0, stop_timeout: float = 10.0,
                 exit_when_done: bool = False, drain_quiet: float = 2.0, drain_timeout: float = 120.0,
                 ready_timeout: float = 30.0, status_period: float = 1.0, log_dir: str | Path | None = None,
                 use_diagnostics: bool = True, out: TextIO | None = None, python: str = sys.executable) -> None:
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise ValueError(f"specs: node names must be unique, got {names}")
        if not specs:
            raise ValueError("specs: empty graph")
        for name, v in (("max_restarts", max_restarts), ("backoff", backoff), ("stop_timeout", stop_timeout),
                        ("drain_quiet", drain_quiet), ("drain_timeout", drain_timeout),
                        ("ready_timeout", ready_timeout), ("status_period", status_period)):
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: must be finite and >= 0, got {v}")
        if exit_when_done and not any(s.oneshot for s in specs):
            raise ValueError("exit_when_done: needs a one-shot node (the bag player: give a bag)")
        self.children = [_Child(s) for s in specs]
        self.by_diag_name = {f"/{s.name}": c for s, c in zip(specs, self.children)}
        self.config = str(config) if config else None
        self.max_restarts, self.backoff, self.backoff_max = int(max_restarts), float(backoff), float(backoff_max)
        self.stop_timeout, self.exit_when_done = float(stop_timeout), bool(exit_when_done)
        self.drain_quiet, self.drain_timeout, self.ready_timeout = float(drain_quiet), float(drain_timeout), \
            float(ready_timeout)
        self.status_period = float(status_period)
        self.log_dir = Path(log_dir) if log_dir else None
        self.use_diagnostics = bool(use_diagnostics)
        self.out = out if out is not None else sys.stdout
        self.python = python
        self.tty = bool(getattr(self.out, "isatty", lambda: False)())
        self._lock = threading.Lock()
        self._status_shown = ""  # what the drawn status line shows (tty)
        self._status_printed = ""  # last printed status content (not a tty)
        self._status_at = 0.0
        self.t0 = time.monotonic()
        self.done_at: float | None = None
        self.monitor: _DiagnosticsMonitor | None = None

    # -- output ----------------------------------------------------------------------------
    def emit(self, text: str) -> None:
        """Print one line (above the status line on a terminal)."""
        with self._lock:
            if self.tty and self._status_shown:
                self.out.write("\r\x1b[K")
            self.out.write(text.rstrip("\n") + "\n")
            if self.tty and self._status_shown:
                self.out.write(self._status_shown)
            self.out.flush()

    def say(self, text: str) -> None:
        self.emit(f"[geocond] {text}")

    def _pump(self, child: _Child, proc: subprocess.Popen) -> None:
        log = None
        if self.log_dir is not None:
            log = open(self.log_dir / f"{child.spec.name}.log", "a", encoding="utf-8")  # noqa: SIM115
        try:
            assert proc.stdout is not None
            for line in proc.stdout:
                child.tail.append(line.rstrip("\n"))
                self.emit(f"[{child.spec.name}] {line}")
                if log is not None:
                    log.write(line)
                    log.flush()
        finally:
            if log is not None:
                log.close()

    def status_line(self, now: float | None = None) -> str:
        now = time.monotonic() if now is None else now
        parts = []
        for c in self.children:
            s = f"{c.spec.name} {c.state}"
            if c.level and c.state in ("starting", "up"):
                s += ":" + {1: "WARN", 2: "ERROR", 3: "STALE"}.get(c.level, str(c.level))
            if c.counts is not None:
                rx, tx, rej, drop = c.counts
                s += f" {rx}/{tx}" + (f" rej{rej}" if rej else "") + (f" drop{drop}" if drop else "")
            if c.restarts:
                s += f" r{c.restarts}"
            parts.append(s)
        total = sum(c.restarts for c in self.children)
        el = int(now - self.t0)
        return f"[geocond {el // 60}:{el % 60:02d}] " + " | ".join(parts) + f" | restarts {total}"

    def _show_status(self, now: float, force: bool = False) -> None:
        if self.status_period <= 0 or (not force and now - self._status_at < self.status_period):
            return
        self._status_at = now
        line = self.status_line(now)
        content = line.split("] ", 1)[-1]
        with self._lock:
            if self.tty:
                width = shutil.get_terminal_size((160, 20)).columns
                self._status_shown = "\r\x1b[K" + line[: max(20, width - 1)]
                self.out.write(self._status_shown)
                self.out.flush()
            elif content != self._status_printed:
                self._status_printed = content
                self.out.write(line + "\n")
                self.out.flush()

    # -- diagnostics -----------------------------------------------------------------------
    def _on_status(self, name: str, level: int, values: dict[str, str]) -> None:
        c = self.by_diag_name.get(name)
        if c is None or not c.running:
            return
        now = time.monotonic()
        try:
            counts = tuple(int(values.get(k, 0)) for k in ("received", "published", "rejected", "dropped"))
        except ValueError:
            counts = c.counts or (0, 0, 0, 0)
        try:
            busy = int(values.get("queued", 0)) > 0 or int(values.get("pending", 0)) > 0
        except ValueError:
            busy = False
        if counts != c.counts or busy:
            c.counts, c.counts_since = counts, now  # type: ignore[assignment]
        c.last_report, c.level, c.values = now, level, values
        if c.state == "starting" and c.driver is None:
            c.state = "up"

    # -- processes -------------------------------------------------------------------------
    def _spawn(self, c: _Child) -> None:
        cmd = c.spec.command(self.config, c.attempt, self.python)
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        try:
            c.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                      text=True, bufsize=1, env=env, process_group=0)
        except OSError as exc:
            c.proc, c.returncode, c.state = None, None, "FAILED"
            self.say(f"cannot start {c.spec.name}: {exc}")
            return
        c.started_at = time.monotonic()
        c.state = "starting" if self.monitor is not None or c.spec.oneshot else "up"
        c.counts, c.last_report, c.level, c.returncode = None, None, 0, None
        if c.spec.managed and self.monitor is not None:
            from geocond_ros.lifecycle import LifecycleDriver

            c.values = {}
            c.driver = LifecycleDriver(self.monitor.node, c.spec.name, timeout=max(self.ready_timeout, 1.0),
                                       reason=lambda: c.values.get("last_transition_error", ""))
        c.reader = threading.Thread(target=self._pump, args=(c, c.proc), daemon=True, name=f"out-{c.spec.name}")
        c.reader.start()
        extra = f", restart {c.attempt}" if c.attempt else ""
        self.say(f"started {c.spec.name} (pid {c.proc.pid}{extra}): {shlex.join(cmd[1:])}")

    def _on_exit(self, c: _Child, now: float) -> None:
        assert c.proc is not None
        rc = c.proc.returncode
        c.returncode = rc
        if c.reader is not None:
            c.reader.join(timeout=2.0)
        if c.spec.oneshot and rc == 0:
            c.state = "done"
            self.say(f"{c.spec.name} finished (exit 0)")
            if self.done_at is None:
                self.done_at = now
            return
        why = _describe_exit(rc)
        if rc == 2:
            c.state = "FAILED"
            self.say(f"{c.spec.name} exited ({why}: bad parameters or input); not restarted")
        elif not c.spec.restart:
            c.state = "FAILED"
            self.say(f"{c.spec.name} exited ({why}); not restarted (one-shot)")
        elif c.restarts >= self.max_restarts:
            c.state = "FAILED"
            self.say(f"{c.spec.name} exited ({why}); {c.restarts} restarts used up (max {self.max_restarts})")
        else:
            delay = min(self.backoff * 2.0 ** c.restarts, self.backoff_max)
            c.state, c.restart_at = "backoff", now + delay
            c.restarts += 1
            self.say(f"{c.spec.name} exited ({why}); restart {c.restarts}/{self.max_restarts} in {delay:.1f} s")
        if c.state == "FAILED":
            for line in list(c.tail)[-5:]:
                self.emit(f"[{c.spec.name}] | {line}")
        if c.spec.oneshot and self.done_at is None:
            self.done_at = now  # the player failed: the run is over (drain what it sent)

    def _drive(self, c: _Child) -> None:
        c.driver.step()
        if c.driver.done:
            if c.driver.failure:
                c.state = "FAILED"
                self.say(f"{c.spec.name}: {c.driver.failure}; it stays {c.driver.state} (pid {c.proc.pid}), not restarted")
            else:
                c.state, c.driver = "up", None
                self.say(f"{c.spec.name} configured and active (managed)")

    def _ready(self, now: float) -> bool:
        others = [c for c in self.children if not c.spec.start_after_ready and c.state != "FAILED"]
        if self.monitor is None:
            return now - self.t0 >= min(3.0, self.ready_timeout)
        if all(c.state == "up" for c in others):
            return True
        if now - self.t0 >= self.ready_timeout:
            late = [c.spec.name for c in others if c.state != "up"]
            self.say(f"starting anyway: {late} not up after {self.ready_timeout:g} s")
            return True
        return False

    def _drained(self, now: float) -> bool:
        assert self.done_at is not None
        if now - self.done_at >= self.drain_timeout:
            self.say(f"drain timeout ({self.drain_timeout:g} s) after the player finished")
            return True
        for c in self.children:
            if c.spec.oneshot or c.state == "FAILED":
                continue
            if c.state == "backoff":
                return False
            if self.monitor is None:
                if now - self.done_at < 2 * self.drain_quiet:
                    return False
                continue
            if c.last_report is None or c.last_report - max(c.counts_since, self.done_at) < self.drain_quiet:
                return False
        return True

    def _signal_group(self, group: list[_Child], signum: int) -> bool:
        """Send ``signum`` to the running children of ``group``, wait; returns whether all exited cleanly."""
        running = [c for c in group if c.running]
        for c in running:
            try:
                assert c.proc is not None
                c.proc.send_signal(signum)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + self.stop_timeout
        clean = True
        for c in running:
            assert c.proc is not None
            try:
                c.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self.say(f"{c.spec.name} did not exit within {self.stop_timeout:g} s; killing it")
                c.proc.kill()
                c.proc.wait()
                clean = False
            if c.reader is not None:
                c.reader.join(timeout=2.0)
            c.returncode = c.proc.returncode
            ok = c.returncode in CLEAN_EXITS
            clean = clean and ok
            c.state = "stopped"
            self.say(f"{c.spec.name} stopped ({_describe_exit(c.returncode)}{'' if ok else ', NOT clean'})")
        return clean

    def shutdown(self, signum: int = signal.SIGTERM) -> bool:
        """Stop every child (player, processing nodes, recorder, in that order); returns whether all were clean."""
        for c in self.children:
            if c.state == "backoff":
                c.state = "stopped"
        first = [c for c in self.children if c.spec.oneshot]
        last = [c for c in self.children if c.spec.stop_last and not c.spec.oneshot]
        middle = [c for c in self.children if c not in first and c not in last]
        clean = True
        for group in (first, middle, last):
            clean = self._signal_group(group, signum) and clean
        return clean

    def run(self, stop: Any = None) -> int:
        """Start the graph and supervise it until a signal, the end (``exit_when_done``) or total failure."""
        from geocond_ros.nodes import StopFlag

        own_flag = stop is None
        stop = StopFlag().install() if own_flag else stop
        try:
            if self.log_dir is not None:
                self.log_dir.mkdir(parents=True, exist_ok=True)
                self.say(f"logs in {self.log_dir}")
            if self.use_diagnostics:
                try:
                    self.monitor = _DiagnosticsMonitor(self._on_status)
                except Exception as exc:  # noqa: BLE001 - status without /diagnostics then
                    self.say(f"no /diagnostics monitor ({exc}); node states from the processes only")
            for c in self.children:
                if not c.spec.start_after_ready:
                    self._spawn(c)
            result = None
            while result is None:
                if self.monitor is not None:
                    self.monitor.spin(0.05)
                else:
                    time.sleep(0.05)
                now = time.monotonic()
                if stop:
                    result = "signal"
                    break
                for c in self.children:
                    if c.driver is not None and c.state == "starting" and c.running:
                        self._drive(c)
                    if c.proc is not None and c.state in ("starting", "up") and c.proc.poll() is not None:
                        self._on_exit(c, now)
                    elif c.state == "backoff" and now >= c.restart_at:
                        c.attempt += 1
                        self._spawn(c)
                    elif c.state == "waiting" and self._ready(now):
                        self._spawn(c)
                if self.exit_when_done and self.done_at is not None and self._drained(now):
                    result = "done"
                elif all(c.state == "FAILED" for c in self.children if not c.spec.oneshot) and \
                        any(not c.spec.oneshot for c in self.children):
                    self.say("every node failed")
                    result = "failed"
                self._show_status(now)
            self._show_status(time.monotonic(), force=True)
            signum = int(stop.signum or signal.SIGTERM) if result == "signal" else int(signal.SIGTERM)
            if result == "signal":
                self.say(f"{signal.Signals(signum).name} received: stopping the graph")
            elif result == "done":
                self.say("player finished and outputs drained: stopping the graph")
            failed = [c.spec.name for c in self.children if c.state == "FAILED"]  # before: stopping marks them
            clean = self.shutdown(signum)
            with self._lock:
                if self.tty and self._status_shown:
                    self.out.write("\n")
                    self._status_shown = ""
            restarts = {c.spec.name: c.restarts for c in self.children if c.restarts}
            self.say(f"graph stopped ({'clean' if clean else 'NOT clean'}); restarts {restarts or 0}"
                     + (f"; failed: {failed}" if failed else ""))
            if not clean or failed or result == "failed":
                return 1
            if result == "signal":
                return 128 + signum
            return 0
        finally:
            for c in self.children:
                if c.running:
                    assert c.proc is not None
                    c.proc.kill()
                    c.proc.wait()
            if self.monitor is not None:
                self.monitor.close()
            if own_flag:
                stop.restore()


# --------------------------------------------------------------------------- command line
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``geocond launch``."""
    parser.add_argument("--bag", default=None, help="replay this MCAP bag through the graph (else: live camera)")
    parser.add_argument("--config", default=None,
                        help=f"ROS 2 params file of the nodes (default {DEFAULT_CONFIG} when it exists)")
    parser.add_argument("--record", default=None, metavar="OUT", help="record the output topics into the new bag OUT")
    parser.add_argument("--no-frontend", dest="frontend", action="store_false",
                        help="do not run the backbone front-end (outputs come from the bag or elsewhere)")
    parser.add_argument("--managed", action="store_true",
                        help="start frontend, predictor and pose_graph as lifecycle nodes; configure + activate them")
    parser.add_argument("--assessor", action="store_true", help="also serve /geocond/assess_edges (the assessor node)")
    parser.add_argument("--rate", type=float, default=None, help="bag replay rate (0 = as fast as acknowledged)")
    parser.add_argument("--loop", action="store_true", help="replay the bag again and again until stopped (soaks)")
    parser.add_argument("--exit-when-done", action="store_true",
                        help="stop the graph once the bag is replayed and the outputs are drained")
    parser.add_argument("--max-restarts", type=int, default=3, help="restarts per node (default 3)")
    parser.add_argument("--backoff", type=float, default=0.5, help="first restart delay, doubled each time (s)")
    parser.add_argument("--stop-timeout", type=float, default=10.0,
                        help="seconds a node gets to exit after a stop signal before SIGKILL")
    parser.add_argument("--drain-quiet", type=float, default=2.0,
                        help="--exit-when-done: seconds of unchanged /diagnostics counters that mean drained")
    parser.add_argument("--drain-timeout", type=float, default=120.0,
                        help="--exit-when-done: stop at the latest this long after the player finished")
    parser.add_argument("--ready-timeout", type=float, default=30.0,
                        help="seconds to wait for the nodes to come up before starting the player")
    parser.add_argument("--status-period", type=float, default=1.0, help="seconds between status updates (0 = off)")
    parser.add_argument("--log-dir", default=None,
                        help="node logs and the pose-graph journal (default: a new temp dir)")
    parser.add_argument("--no-diagnostics", dest="use_diagnostics", action="store_false",
                        help="do not listen to /diagnostics (states from the processes only)")
    parser.add_argument("--dry-run", action="store_true", help="print the node commands and exit")


def run(args: argparse.Namespace) -> int:
    """``geocond launch`` with parsed ``args``; returns the exit status."""
    def fail(text: str) -> int:
        print(f"geocond launch: error: {text}", file=sys.stderr, flush=True)
        return 2

    from geocond_ros.envcheck import EnvironmentMismatch, check_ros_start, one_line

    try:
        check_ros_start()
    except EnvironmentMismatch as exc:
        return fail(one_line(exc))

    config = args.config if args.config is not None else (str(DEFAULT_CONFIG) if DEFAULT_CONFIG.is_file() else None)
    if config is not None and not Path(config).is_file():
        return fail(f"--config: {config!r} is not a file")
    if args.exit_when_done and args.bag is None:
        return fail("--exit-when-done needs --bag (a live graph never finishes)")
    if args.loop and (args.bag is None or args.exit_when_done):
        return fail("--loop needs --bag and cannot be combined with --exit-when-done (a looped bag never finishes)")
    if args.record is not None and Path(args.record).exists():
        return fail(f"--record: {args.record!r} exists (the recorder creates a new bag)")
    if args.bag is not None and not Path(args.bag).exists():
        return fail(f"--bag: {args.bag!r} does not exist")
    if args.managed and not args.use_diagnostics:
        return fail("--managed needs the /diagnostics monitor (its node drives the transitions): drop --no-diagnostics")
    if args.rate is not None and not (math.isfinite(args.rate) and args.rate >= 0):
        return fail(f"--rate: {args.rate} must be >= 0")
    if args.dry_run:
        log_dir = Path(args.log_dir or "<log-dir>")
    else:
        log_dir = Path(args.log_dir) if args.log_dir else Path(tempfile.mkdtemp(prefix="geocond_launch_"))
    try:
        specs = build_graph(args.bag, record=args.record, frontend=args.frontend, rate=args.rate, loop=args.loop,
                            journal=log_dir / "pose_graph.journal.jsonl", managed=args.managed, assessor=args.assessor)
    except ValueError as exc:
        return fail(str(exc))
    if args.bag is not None and not args.frontend and BACKBONE_OUTPUT not in bag_topic_types(args.bag):
        print(f"geocond launch: warning: the bag has no {BACKBONE_OUTPUT} and --no-frontend: the predictor gets "
              "outputs only from another publisher", file=sys.stderr, flush=True)
    try:  # checks the restart count, delays and timeouts: before a dry run's plan too (it starts nothing)
        sup = Supervisor(specs, config=config, max_restarts=args.max_restarts, backoff=args.backoff,
                         stop_timeout=args.stop_timeout, exit_when_done=args.exit_when_done,
                         drain_quiet=args.drain_quiet, drain_timeout=args.drain_timeout,
                         ready_timeout=args.ready_timeout, status_period=args.status_period, log_dir=log_dir,
                         use_diagnostics=args.use_diagnostics)
    except ValueError as exc:
        return fail(str(exc))
    if args.dry_run:
        for s in specs:
            print(shlex.join(s.command(config, python="python")))
        return 0
    return sup.run()


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m geocond_ros.supervisor",
                                     description="Run the GeoCond node graph as supervised processes.")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
