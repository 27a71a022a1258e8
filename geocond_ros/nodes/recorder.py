"""``recorder``: record chosen topics (raw CDR) into a new MCAP rosbag2 bag.

Usage::

    python -m geocond_ros.nodes.recorder --output out/run1 --topic /geocond/edges \\
        --topic /geocond/pose_graph:msg_defs/msg/PoseGraphEstimate [--all] [--ros-args ...]

A topic given as ``name:pkg/msg/Type`` is subscribed at once; a bare name is subscribed as
soon as a publisher shows up in the ROS graph (its type is taken from there). ``--all``
records every topic that appears (except ``exclude``). Subscriptions are raw (the CDR bytes
are written untouched) with a QoS adapted to the publishers found
(:func:`geocond_ros.qos.adapt_subscription_qos`: reliable unless a publisher is best effort).
Log time = receive time on the node's clock.

Nothing received is lost on shutdown: on SIGINT / SIGTERM the recorder stops, takes every
message still queued in its subscriptions, then closes the bag (MCAP summary and
``metadata.yaml``). Every ``flush_period`` seconds the pending chunk is written to disk, so
even a killed recorder (SIGKILL) leaves a bag that :class:`geocond_ros.bag.BagReader` replays
up to the last flush. ``/diagnostics``: received = messages taken from the topics, published = messages
written to the bag, rejected = messages or topics that could not be recorded.

Exit status: 0 after a clean shutdown; 2 bad arguments or the output exists; 130 / 143 are
not used (a signal is the normal way to stop the recorder).
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any, Sequence

from geocond_ros.nodes import Limit, add_ros_args, declare_parameters, msg_class, run_node, StopFlag

NODE_NAME = "recorder"

PARAMETERS: dict[str, tuple[Any, str]] = {
    "output": ("", "New bag folder to create (must not exist)."),
    "topics": ([], "Topics to record: 'name' (type from the graph) or 'name:pkg/msg/Type'."),
    "all_topics": (False, "Record every topic that appears in the graph (except 'exclude')."),
    "exclude": (["/rosout", "/parameter_events"], "Topics never recorded by all_topics."),
    "qos_depth": (100, "KEEP_LAST depth of the subscriptions."),
    "discovery_period": (0.2, "Seconds between looks at the ROS graph for new publishers."),
    "flush_period": (1.0, "Seconds between flushes of the pending chunk to disk (0 = only at close)."),
    "drain_timeout": (3.0, "Seconds at most to take queued messages after a stop signal."),
    "compress": (False, "zstd-compress the MCAP chunks."),
    "diagnostics_period": (1.0, "Seconds between /diagnostics reports."),
}

#: argparse dest -> parameter (flags given on the command line override the parameter)
_CLI_TO_PARAM = {k: k for k in ("output", "topics", "all_topics", "qos_depth", "flush_period", "compress")}
#: Valid values of every numeric parameter, checked at start-up (exit 2 naming the first bad one).
LIMITS: dict[str, Limit] = {
    "qos_depth": Limit(1, 100_000),
    "discovery_period": Limit(0, 3600, lo_open=True),
    "flush_period": Limit(0, 3600),
    "drain_timeout": Limit(0, 86_400),
    "diagnostics_period": Limit(0, 3600, lo_open=True),
}


def parse_topic_spec(spec: str) -> tuple[str, str | None]:
    """``'/a'`` -> ``('/a', None)``; ``'/a:pkg/msg/T'`` -> ``('/a', 'pkg/msg/T')``."""
    name, _, msgtype = spec.partition(":")
    if not name:
        raise ValueError(f"topics: {spec!r} has an empty topic name")
    if msgtype and msgtype.count("/") not in (1, 2):
        raise ValueError(f"topics: {spec!r}: type {msgtype!r} is not pkg/msg/Type")
    return name, (msgtype or None)


def _node_class() -> type:
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from geocond_ros.bag import BagError, BagWriter
    from geocond_ros.diagnostics import NodeHealth, attach_diagnostics
    from geocond_ros.qos import adapt_subscription_qos, qos_to_rosbags

    class Recorder(Node):
        """The recorder node; :meth:`record` runs until stopped and returns the exit status."""

        def __init__(self, context: Any, parameter_overrides: list | None = None, stop: StopFlag | None = None) -> None:
            super().__init__(NODE_NAME, context=context, parameter_overrides=parameter_overrides or [])
            self.params = declare_parameters(self, PARAMETERS, LIMITS)
            self.stop = stop if stop is not None else StopFlag()
            self.health = NodeHealth(self.get_fully_qualified_name(), "bag")
            attach_diagnostics(self, self.health, float(self.params["diagnostics_period"]))
            self.executor_ = SingleThreadedExecutor(context=context)
            self.executor_.add_node(self)
            self.writer: BagWriter | None = None
            self.subs: dict[str, Any] = {}
            self.failed: set[str] = set()
            self.wanted: dict[str, str | None] = {}

        def _err(self, text: str) -> None:
            print(f"{NODE_NAME}: error: {text}", file=sys.stderr, flush=True)

        def _on_message(self, topic: str, data: bytes) -> None:
            t = self.get_clock().now().nanoseconds
            self.health.received()
            try:
                assert self.writer is not None
                self.writer.write(topic, t, data)
            except Exception as exc:  # noqa: BLE001 - count, report, keep recording
                self.health.rejected(f"{topic}: not written ({exc})")
                return
            self.health.published()

        def _subscribe(self, topic: str, msgtype: str) -> None:
            assert self.writer is not None
            infos = self.get_publishers_info_by_topic(topic)
            qos = adapt_subscription_qos([i.qos_profile for i in infos], int(self.params["qos_depth"]))
            try:
                cls = msg_class(msgtype)
                self.writer.add_topic(topic, msgtype, [qos_to_rosbags(i.qos_profile) for i in infos]
                                      or [qos_to_rosbags(qos)])
            except (ImportError, BagError) as exc:
                self._err(f"topic {topic}: {exc}; not recorded")
                self.health.rejected(f"topic {topic}: {exc}")
                self.failed.add(topic)
                return
            self.subs[topic] = self.create_subscription(
                cls, topic, lambda data, _t=topic: self._on_message(_t, data), qos, raw=True)
            self.health.set_value("topics", ",".join(sorted(self.subs)))
            print(f"{NODE_NAME}: recording {topic} [{msgtype}]", flush=True)

        def _discover(self) -> None:
            graph = dict(self.get_topic_names_and_types())
            todo = dict(self.wanted)
            if self.params["all_topics"]:
                for name, types in graph.items():
                    if name not in self.params["exclude"] and name not in todo:
                        todo[name] = None
            for topic, msgtype in todo.items():
                if topic in self.subs or topic in self.failed:
                    continue
                if msgtype is None:
                    types = graph.get(topic)
                    if not types:
                        continue  # no publisher yet
                    if len(types) > 1:
                        self.health.set_warning(f"{topic} has several types {types}; recording {types[0]}")
                    msgtype = types[0]
                self._subscribe(topic, msgtype)

        def record(self) -> int:
            p = self.params
            if not p["output"]:
                self._err("no output given (--output or -p output:=...)")
                return 2
            try:
                for spec in p["topics"]:
                    name, msgtype = parse_topic_spec(spec)
                    self.wanted[name] = msgtype
            except ValueError as exc:
                self._err(str(exc))
                return 2
            if not self.wanted and not p["all_topics"]:
                self._err("nothing to record: give --topic NAME[:TYPE] or --all")
                return 2
            try:
                self.writer = BagWriter(p["output"], compress=bool(p["compress"]))
            except (BagError, OSError) as exc:
                self._err(str(exc))
                return 2
            t_start = time.monotonic()
            try:
                self._discover()
                self.create_timer(float(p["discovery_period"]), self._discover)
                if float(p["flush_period"]) > 0:
                    self.create_timer(float(p["flush_period"]), self.writer.flush)
                while not self.stop:
                    self.executor_.spin_once(timeout_sec=0.1)
                # drain: take what the subscriptions still hold (3 idle spins in a row = empty)
                deadline = time.monotonic() + float(p["drain_timeout"])
                idle = 0
                while idle < 3 and time.monotonic() < deadline:
                    before = self.health.counts["received"]
                    self.executor_.spin_once(timeout_sec=0.05)
                    idle = idle + 1 if self.health.counts["received"] == before else 0
            finally:
                self.writer.close()
            n = self.writer.message_count
            print(f"{NODE_NAME}: wrote {n} messages on {len(self.writer.topics)} topics to {p['output']} in "
                  f"{time.monotonic() - t_start:.2f} s", flush=True)
            return 0

    return Recorder


def add_arguments(parser: argparse.ArgumentParser, *, positional_output: bool = False) -> None:
    """The recorder's flags (all optional overrides of the ROS parameters)."""
    if positional_output:
        parser.add_argument("output", metavar="OUT", help=PARAMETERS["output"][1])
    else:
        parser.add_argument("--output", "-o", default=None, help=PARAMETERS["output"][1])
    parser.add_argument("--topic", "--topics", dest="topics", nargs="+", action="extend", default=None,
                        metavar="NAME[:TYPE]", help=PARAMETERS["topics"][1])
    parser.add_argument("--all", dest="all_topics", action="store_const", const=True, default=None,
                        help=PARAMETERS["all_topics"][1])
    parser.add_argument("--qos-depth", dest="qos_depth", type=int, default=None, help=PARAMETERS["qos_depth"][1])
    parser.add_argument("--flush-period", dest="flush_period", type=float, default=None,
                        help=PARAMETERS["flush_period"][1])
    parser.add_argument("--compress", action="store_const", const=True, default=None,
                        help=PARAMETERS["compress"][1])
    add_ros_args(parser)


def run(args: argparse.Namespace) -> int:
    """Run the recorder with parsed ``args`` until SIGINT / SIGTERM; returns the exit status."""
    return run_node(NODE_NAME, _node_class(), args, _CLI_TO_PARAM, work="record")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m geocond_ros.nodes.recorder",
                                     description="Record topics (raw CDR) into a new MCAP rosbag2 bag.")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
