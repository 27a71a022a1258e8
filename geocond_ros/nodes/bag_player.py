"""``bag_player``: replay an MCAP rosbag2 bag into live topics (raw CDR, reliable QoS).

Usage::

    python -m geocond_ros.nodes.bag_player --bag bags/demo [--topics /a /b] [--rate 1.0]
        [--loop [--loop-count N]] [--start-offset S] [--remap /a:=/b ...]
        [--wait-for-subscribers N [--wait-topics /x ...]] [--ros-args -p rate:=2.0 ...]

Messages are read with :class:`geocond_ros.bag.BagReader` and published byte for byte
(``Publisher.publish(bytes)``) in bag order, paced by their log times: ``rate`` 1.0 is real
time, 2.0 twice as fast, 0 as fast as the subscribers acknowledge. ``start_offset`` skips the
first seconds of the bag (relative to its first message). Publishers are RELIABLE with a
KEEP_LAST ``qos_depth`` history (TRANSIENT_LOCAL for topics recorded as latched). Flow
control: whenever ``qos_depth`` messages of a topic are unacknowledged (the writer history is
full) the player waits for their acknowledgement before publishing more, so a fast replay never
overwrites a sample a subscriber still needs; before exiting it waits for all of them. (Fast DDS
piggybacks a heartbeat when the history fills, so these waits are short; the final wait for a
tail of fewer than ``qos_depth`` messages lasts until the writer's next periodic heartbeat, 3 s
by default.)

Damaged bags: every intact message is replayed, each problem is printed on stderr
(``bag_player: DAMAGED BAG: ...`` with file, byte offset and first affected message index),
and the exit status is 1.

``/diagnostics``: received = messages read from the bag, published = messages published,
rejected = bag problems (and topics whose type cannot be imported), dropped = messages not
acknowledged in time, latency = how late each publish was against its schedule (rate > 0).

Exit status: 0 success; 1 damaged bag (intact messages replayed) or a topic whose type cannot
be published; 2 bad arguments / unreadable bag / subscribers did not appear in time; 3 some
messages were not acknowledged within ``ack_timeout``; 130 / 143 interrupted (SIGINT / SIGTERM).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
import sys
import time
from typing import Any, Sequence

from geocond_ros.nodes import Limit, msg_class, run_node
from geocond_ros.nodes.params import DIAGNOSTICS_PERIOD, QOS_DEPTH, Param, Parameters

NODE_NAME = "bag_player"

#: Every parameter, declared once (rclpy declaration, start-up validation and command-line flag).
SPEC = Parameters([
    Param("bag", "", "Bag to replay: a rosbag2 folder (metadata.yaml + .mcap) or one .mcap file.", flag=True),
    Param("topics", [], "Topics to replay (bag names, before remapping); empty = every topic of the bag.",
          flag=("--topics", "--topic"), metavar="TOPIC"),
    Param("rate", 1.0, "Playback speed factor: 1.0 = real time, 2.0 = twice as fast, 0 = as fast as possible.",
          Limit(0.0, 1e6), flag=True),
    Param("loop", False, "Replay the bag repeatedly.", flag=True),
    Param("loop_count", 0, "With loop: number of passes (0 = until interrupted).", Limit(0, 1_000_000_000), flag=True),
    Param("start_offset", 0.0, "Seconds of the bag to skip, counted from its first message.", Limit(0.0, 1e9),
          flag=True),
    Param("remap", [], "Topic remappings 'bag_topic:=live_topic'.", flag=True, metavar="FROM:=TO", action="append"),
    Param("wait_for_subscribers", 0, "Before playing, wait until every topic (or every wait_topics entry) has at "
                                     "least this many subscribers.", Limit(0, 10_000), flag=True, metavar="N"),
    Param("wait_topics", [], "Live topic names wait_for_subscribers applies to; empty = every replayed topic.",
          flag=True, metavar="TOPIC"),
    Param("wait_timeout", 30.0, "Seconds to wait for subscribers before giving up (exit status 2).",
          Limit(0, 86_400), flag=True),
    Param("settle_time", 0.3, "Seconds to wait after subscribers matched (lets both sides finish discovery).",
          Limit(0, 86_400), flag=True),
    Param("ack_timeout", 30.0, "Seconds to wait for acknowledgements (flow control and before exiting).",
          Limit(0, 86_400, lo_open=True), flag=True),
    QOS_DEPTH(100, "KEEP_LAST depth of the reliable publishers.", flag=True),
    DIAGNOSTICS_PERIOD,
])
#: parameter -> (default, description), and the valid values checked at start-up (exit 2 naming the first bad one)
PARAMETERS: dict[str, tuple[Any, str]] = SPEC.table
LIMITS: dict[str, Limit] = SPEC.limits


def parse_remaps(items: Sequence[str]) -> dict[str, str]:
    """``['/a:=/b', ...]`` -> ``{'/a': '/b'}``; ``ValueError`` names a malformed entry."""
    out = {}
    for it in items:
        if ":=" not in it:
            raise ValueError(f"remap: {it!r} is not of the form /from:=/to")
        a, b = it.split(":=", 1)
        if not a or not b:
            raise ValueError(f"remap: {it!r} has an empty side")
        out[a] = b
    return out


def _node_class() -> type:
    from rclpy.duration import Duration

    from geocond_ros.bag import BagError, BagReader
    from geocond_ros.nodes.base import node_base
    from geocond_ros.qos import reliable_qos, rosbags_to_qos

    class BagPlayer(node_base()):
        """The player node; :meth:`play` runs the replay and returns the exit status."""

        NAME, PARAMETERS = NODE_NAME, SPEC

        def hardware_id(self) -> str:
            return "bag"

        def configure(self) -> None:
            self.published_count = 0
            self.issues: list[Any] = []

        # ------------------------------------------------------------- helpers
        def _spin(self, seconds: float) -> None:
            """Serve timers for ``seconds`` (0 = one non-blocking pass)."""
            end = time.monotonic() + max(0.0, seconds)
            while True:
                self.executor_.spin_once(timeout_sec=max(0.0, min(0.05, end - time.monotonic())))
                if time.monotonic() >= end or self.stop:
                    return

        def _wait_acked(self, pub: Any) -> bool:
            return bool(pub.wait_for_all_acked(Duration(seconds=float(self.params["ack_timeout"]))))

        # ------------------------------------------------------------- main job
        def play(self) -> int:  # noqa: C901 - one linear procedure
            p = self.params
            rate, depth = float(p["rate"]), int(p["qos_depth"])
            if not p["bag"]:
                self.error("no bag given (--bag or -p bag:=...)")
                return 2
            if not (math.isfinite(rate) and rate >= 0):
                self.error(f"rate: {rate} must be >= 0 (0 = as fast as possible)")
                return 2
            if depth < 1 or float(p["start_offset"]) < 0 or int(p["loop_count"]) < 0:
                self.error("qos_depth must be >= 1, start_offset and loop_count >= 0")
                return 2
            try:
                remaps = parse_remaps(p["remap"])
                reader = BagReader(p["bag"])
                bag_topics = reader.topics
            except (ValueError, BagError, OSError) as exc:
                self.error(str(exc))
                return 2
            if not bag_topics:
                bag_path = Path(p["bag"])
                empty = bag_path.is_file() and bag_path.stat().st_size == 0
                self.error(f"bag {bag_path}: " + ("empty file (0 bytes), not an MCAP bag" if empty else
                                                 "holds no topic (not a recorded MCAP bag, or an empty one)"))
                return 2
            wanted = list(p["topics"]) or sorted(bag_topics)
            unknown = [t for t in wanted if t not in bag_topics]
            if unknown:
                self.error(f"topics {unknown} are not in the bag (it has {sorted(bag_topics)})")
                return 2
            bad_remap = [a for a in remaps if a not in bag_topics]
            if bad_remap:
                self.error(f"remap: {bad_remap} are not topics of the bag")
                return 2
            status = 0
            pubs: dict[str, Any] = {}
            for t in wanted:
                info = bag_topics[t]
                try:
                    cls = msg_class(info.msgtype)
                except ImportError as exc:
                    self.error(f"topic {t}: {exc}; not replayed")
                    self.health.rejected(f"topic {t}: type {info.msgtype} not importable")
                    status = 1
                    continue
                qos = rosbags_to_qos(info.offered_qos[0], depth) if info.offered_qos else reliable_qos(depth)
                pubs[t] = self.create_publisher(cls, remaps.get(t, t), qos)
            if not pubs:
                self.error("nothing to replay")
                return 2
            n_subs = int(p["wait_for_subscribers"])
            waited = list(pubs.values())
            if p["wait_topics"]:
                live = {pub.topic_name: pub for pub in pubs.values()}
                missing = [t for t in p["wait_topics"] if t not in live]
                if missing:
                    self.error(f"wait_topics: {missing} are not replayed topics (live names: {sorted(live)})")
                    return 2
                waited = [live[t] for t in p["wait_topics"]]
            if n_subs > 0:
                deadline = time.monotonic() + float(p["wait_timeout"])
                while any(pub.get_subscription_count() < n_subs for pub in waited):
                    if self.stop:
                        return self.stop.exit_code
                    if time.monotonic() > deadline:
                        missing = [pub.topic_name for pub in waited if pub.get_subscription_count() < n_subs]
                        self.error(f"fewer than {n_subs} subscribers on {missing} after {p['wait_timeout']} s")
                        return 2
                    self._spin(0.02)
                self._spin(float(p["settle_time"]))
            passes = (int(p["loop_count"]) or math.inf) if p["loop"] else 1
            t_wall = time.monotonic()
            unacked = dict.fromkeys(pubs, 0)
            chunk = depth  # history full -> Fast DDS piggybacks a heartbeat -> prompt acks
            done = 0
            first_issues: list[Any] | None = None
            base = reader.start_time_ns
            while done < passes and not self.stop:
                start_ns = None if base is None else base + int(round(float(p["start_offset"]) * 1e9))
                wall0 = t0 = None
                last_spin = time.monotonic()
                for m in reader.messages(list(pubs), start_ns=start_ns):
                    if self.stop:
                        break
                    if base is None:  # bag without metadata: offsets count from the first message read
                        base = m.log_time_ns
                        start_ns = base + int(round(float(p["start_offset"]) * 1e9))
                    if m.log_time_ns < start_ns:
                        continue
                    self.health.received()
                    now = time.monotonic()
                    if wall0 is None:
                        wall0, t0 = now, m.log_time_ns
                    if rate > 0:
                        due = wall0 + max(0, m.log_time_ns - t0) / 1e9 / rate
                        while now < due and not self.stop:
                            self.executor_.spin_once(timeout_sec=min(0.05, due - now))
                            now = time.monotonic()
                        last_spin = now
                        self.health.record_latency(max(0.0, now - due))
                    elif now - last_spin > 0.1:
                        self._spin(0.0)
                        last_spin = now
                    if self.stop:
                        break
                    pub = pubs[m.topic]
                    pub.publish(m.data)
                    self.published_count += 1
                    self.health.published()
                    unacked[m.topic] += 1
                    if unacked[m.topic] >= chunk:
                        if not self._wait_acked(pub):
                            self.health.dropped(reason=f"{pub.topic_name}: not acknowledged within "
                                                       f"{p['ack_timeout']} s")
                        unacked[m.topic] = 0
                if first_issues is None:
                    first_issues = list(reader.issues)
                    for issue in first_issues:
                        print(f"{NODE_NAME}: DAMAGED BAG: {issue}", file=sys.stderr, flush=True)
                        self.health.rejected(str(issue))
                    if first_issues:
                        status = 1
                done += 1
            self.issues = first_issues or []
            acked = all([self._wait_acked(pub) for pub in pubs.values()])
            if not acked:
                self.error(f"not every message was acknowledged within {p['ack_timeout']} s")
                self.health.dropped(reason="final acknowledgement timeout")
                if status == 0:
                    status = 3
            self._spin(0.0)
            print(f"{NODE_NAME}: published {self.published_count} messages on {len(pubs)} topics in "
                  f"{time.monotonic() - t_wall:.2f} s ({done} pass{'es' if done != 1 else ''}, rate {rate:g}); "
                  f"{len(self.issues)} bag issue(s); acknowledged: {acked}", flush=True)
            if self.stop:
                return self.stop.exit_code
            return status

    return BagPlayer


def add_arguments(parser: argparse.ArgumentParser, *, positional_bag: bool = False) -> None:
    """The player's flags (all optional overrides of the ROS parameters; ``positional_bag``: the bag is
    the positional ``BAG``, as in ``geocond play BAG``) and ``--ros-args``."""
    SPEC.add_arguments(parser, positional={"bag": "BAG"} if positional_bag else None)


def run(args: argparse.Namespace) -> int:
    """Run the player with parsed ``args``; returns the exit status."""
    return run_node(NODE_NAME, _node_class, args, SPEC.cli, work="play")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m geocond_ros.nodes.bag_player",
                                     description="Replay an MCAP rosbag2 bag into live topics (raw CDR).")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
