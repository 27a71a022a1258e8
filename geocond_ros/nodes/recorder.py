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

from geocond_ros.nodes import Limit, msg_class, run_node
from geocond_ros.nodes.params import DIAGNOSTICS_PERIOD, QOS_DEPTH, Param, Parameters

NODE_NAME = "recorder"

#: Every parameter, declared once (rclpy declaration, start-up validation and command-line flag).
SPEC = Parameters([
    Param("output", "", "New bag folder to create (must not exist).", flag=("--output", "-o")),
    Param("topics", [], "Topics to record: 'name' (type from the graph) or 'name:pkg/msg/Type'.",
          flag=("--topic", "--topics"), metavar="NAME[:TYPE]"),
    Param("all_topics", False, "Record every topic that appears in the graph (except 'exclude').", flag=("--all",)),
    Param("exclude", ["/rosout", "/parameter_events"], "Topics never recorded by all_topics."),
    QOS_DEPTH(100, "KEEP_LAST depth of the subscriptions.", flag=True),
    Param("discovery_period", 0.2, "Seconds between looks at the ROS graph for new publishers.",
          Limit(0, 3600, lo_open=True)),
    Param("flush_period", 1.0, "Seconds between flushes of the pending chunk to disk (0 = only at close).",
          Limit(0, 3600), flag=True),
    Param("drain_timeout", 3.0, "Seconds at most to take queued messages after a stop signal.", Limit(0, 86_400)),
    Param("compress", False, "zstd-compress the MCAP chunks.", flag=True),
    DIAGNOSTICS_PERIOD,
])
#: parameter -> (default, description), and the valid values checked at start-up (exit 2 naming the first bad one)
PARAMETERS: dict[str, tuple[Any, str]] = SPEC.table
LIMITS: dict[str, Limit] = SPEC.limits


def parse_topic_spec(spec: str) -> tuple[str, str | None]:
    """``'/a'`` -> ``('/a', None)``; ``'/a:pkg/msg/T'`` -> ``('/a', 'pkg/msg/T')``."""
    name, _, msgtype = spec.partition(":")
    if not name:
        raise ValueError(f"topics: {spec!r} has an empty topic name")
    if msgtype and msgtype.count("/") not in (1, 2):
        raise ValueError(f"topics: {spec!r}: type {msgtype!r} is not pkg/msg/Type")
    return name, (msgtype or None)


def _node_class() -> type:

    from geocond_ros.bag import BagError, BagWriter
    from geocond_ros.nodes.base import node_base
    from geocond_ros.qos import adapt_subscription_qos, qos_to_rosbags

    class Recorder(node_base()):
        """The recorder node; :meth:`record` runs until stopped and returns the exit status."""

        NAME, PARAMETERS = NODE_NAME, SPEC

        def hardware_id(self) -> str:
            return "bag"

        def configure(self) -> None:
            self.writer: BagWriter | None = None
            self.subs: dict[str, Any] = {}
            self.failed: set[str] = set()
            self.wanted: dict[str, str | None] = {}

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
                self.error(f"topic {topic}: {exc}; not recorded")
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
                self.error("no output given (--output or -p output:=...)")
                return 2
            try:
                for spec in p["topics"]:
                    name, msgtype = parse_topic_spec(spec)
                    self.wanted[name] = msgtype
            except ValueError as exc:
                self.error(str(exc))
                return 2
            if not self.wanted and not p["all_topics"]:
                self.error("nothing to record: give --topic NAME[:TYPE] or --all")
                return 2
            try:
                self.writer = BagWriter(p["output"], compress=bool(p["compress"]))
            except (BagError, OSError) as exc:
                self.error(str(exc))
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
    """The recorder's flags (all optional overrides of the ROS parameters; ``positional_output``: the
    bag folder is the positional ``OUT``, as in ``geocond record OUT``) and ``--ros-args``."""
    SPEC.add_arguments(parser, positional={"output": "OUT"} if positional_output else None)


def run(args: argparse.Namespace) -> int:
    """Run the recorder with parsed ``args`` until SIGINT / SIGTERM; returns the exit status."""
    return run_node(NODE_NAME, _node_class, args, SPEC.cli, work="record")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m geocond_ros.nodes.recorder",
                                     description="Record topics (raw CDR) into a new MCAP rosbag2 bag.")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
