"""The GeoCond node graph, described once: a list of :class:`NodeSpec` built by :func:`build_graph`.

``geocond launch`` (:mod:`geocond_ros.supervisor`) runs the list as supervised processes;
``launch/geocond.launch.py`` and ``launch/geocond_bag.launch.py`` turn the same list into
``launch_ros`` nodes (:func:`to_launch_nodes`) on a real ROS 2 install. Modes:

* live camera (no bag): ``batcher`` -> ``frontend`` -> ``predictor`` -> ``pose_graph``;
* a bag with ``/geocond/image_batch`` and precomputed ``/geocond/backbone_output``:
  ``predictor``, ``pose_graph`` and ``bag_player`` (no front-end);
* a bag with image batches only: the ``frontend`` is added; a bag of raw
  ``sensor_msgs/Image`` (+ ``CameraInfo``) topics also gets a ``batcher`` on that topic;
* ``frontend=False`` leaves the front-end out in every mode (outputs come from elsewhere);
* ``record=OUT`` adds a ``recorder`` of :data:`RECORD_TOPICS` into the new bag ``OUT``;
* ``assessor=True`` adds the ``assessor`` (the ``/geocond/assess_edges`` service for loop-closure
  verification; the frontend's backbone and the predictor's model, from the same params file);
* ``managed=True`` starts :data:`MANAGED_NODES` as lifecycle nodes (``--managed``): they wait
  unconfigured until the supervisor (or ``ros2 lifecycle set``) configures and activates them, or,
  with ``autostart=True`` (the launch files' ``managed:=true``), configure and activate themselves.

Each node runs as ``python -m geocond_ros.nodes.<name> [flags] --ros-args --params-file C
[-p name:=value ...]`` (:meth:`NodeSpec.command`). Imports no rclpy.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping

__all__ = ["DEFAULT_CONFIG", "RECORD_TOPICS", "MANAGED_NODES", "IMAGE_BATCH", "BACKBONE_OUTPUT", "NodeSpec", "build_graph",
           "bag_topic_types", "ros_value", "to_launch_nodes"]

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "config" / "geocond.yaml"
"""The repository's ``config/geocond.yaml`` (installed: ``share/geocond_ros/config/geocond.yaml``)."""

IMAGE_BATCH = "/geocond/image_batch"
BACKBONE_OUTPUT = "/geocond/backbone_output"
IMAGE_TYPE = "sensor_msgs/msg/Image"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"

RECORD_TOPICS: tuple[str, ...] = (
    "/geocond/edges:msg_defs/msg/EdgeReliabilityArray",
    "/geocond/pose_graph:msg_defs/msg/PoseGraphEstimate",
    "/geocond/poses:geometry_msgs/msg/PoseArray",
    "/geocond/capture_request:msg_defs/msg/CaptureRequest",
    "/geocond/edge_markers:visualization_msgs/msg/MarkerArray",
)
"""What ``--record`` records (``topic:type``, subscribed at the recorder's start)."""

MANAGED_NODES = ("frontend", "predictor", "pose_graph")
"""The nodes that can start as lifecycle (managed) nodes."""

@dataclass(frozen=True)
class NodeSpec:
    """One node of the graph.

    Attributes:
        name: node name = module ``geocond_ros.nodes.<name>`` = console script.
        args: command-line flags of the node (they override the params file).
        params: extra ``-p name:=value`` overrides, as ``(name, value)`` pairs.
        restart: restart the node when it exits while the graph runs.
        oneshot: exit status 0 means "finished" (the bag player), not a crash.
        start_after_ready: start once every other node is up (reported on /diagnostics).
        stop_last: stop after the others (the recorder drains what they sent).
        output_flag: flag in ``args`` whose value names a new output; restart N appends ``.restartN``.
        managed: a lifecycle node (``--managed`` in ``args``): configured and activated once started.
    """

    name: str
    args: tuple[str, ...] = ()
    params: tuple[tuple[str, Any], ...] = ()
    restart: bool = True
    oneshot: bool = False
    start_after_ready: bool = False
    stop_last: bool = False
    output_flag: str | None = None
    managed: bool = False

    @property
    def module(self) -> str:
        return f"geocond_ros.nodes.{self.name}"

    @property
    def executable(self) -> str:
        """Console script of the node (``ros2 run geocond_ros <executable>``)."""
        return self.name

    def argv(self, attempt: int = 0) -> list[str]:
        """The node's flags for start number ``attempt`` (0 = first start)."""
        out = list(self.args)
        if attempt and self.output_flag in out:
            k = out.index(self.output_flag) + 1
            out[k] = f"{out[k]}.restart{attempt}"
        return out

    def ros_args(self, config: str | Path | None) -> list[str]:
        """``--params-file C`` and the ``-p`` overrides (without the leading ``--ros-args``).

        Overrides are node-qualified (``-p node:name:=value``): rcl gives a params file's
        node section precedence over a plain ``-p name:=value`` (which is a ``/**`` wildcard), so
        a plain override of a value the file sets would be silently ignored."""
        out = ["--params-file", str(config)] if config else []
        for k, v in self.params:
            out += ["-p", f"{self.name}:{k}:={ros_value(v)}"]
        return out

    def command(self, config: str | Path | None, attempt: int = 0, python: str = sys.executable) -> list[str]:
        """``[python, -u, -m, module, flags..., --ros-args, ...]``."""
        cmd = [python, "-u", "-m", self.module, *self.argv(attempt)]
        ros = self.ros_args(config)
        return cmd + (["--ros-args", *ros] if ros else [])


def ros_value(v: Any) -> str:
    """A parameter value as rcl's ``-p name:=value`` YAML (strings double-quoted, floats with a point)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return (".inf" if v > 0 else "-.inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(ros_value(x) for x in v) + "]"
    raise TypeError(f"parameter value {v!r}: unsupported type {type(v).__name__}")


def bag_topic_types(bag: str | Path) -> dict[str, str]:
    """``{topic: pkg/msg/Type}`` of a bag (``ValueError`` when it cannot be read)."""
    from geocond_ros.bag import BagError, BagReader

    try:
        return {name: t.msgtype for name, t in BagReader(bag).topics.items()}
    except (BagError, OSError) as exc:
        raise ValueError(f"bag: cannot read {str(bag)!r} ({exc})") from None


def build_graph(bag: str | Path | None = None, *, record: str | Path | None = None, frontend: bool = True,
                rate: float | None = None, journal: str | Path | None = None,
                bag_topics: Mapping[str, str] | None = None, loop: bool = False,
                managed: bool = False, assessor: bool = False, autostart: bool = False) -> list[NodeSpec]:
    """The node graph for a mode (see module docstring), in start order (the player last).

    ``loop`` replays the bag repeatedly (the player's ``--loop``) until the graph is stopped;
    ``managed`` starts :data:`MANAGED_NODES` as lifecycle nodes, with their ``autostart`` parameter set to
    ``autostart`` (True: each configures and activates itself, for launchers that drive no transitions;
    False: they wait for ``geocond launch`` or ``ros2 lifecycle set``); ``assessor`` adds the AssessEdges
    service node.

    ``bag_topics`` (``{topic: type}``) skips reading the bag. ``ValueError`` when a bag has
    neither image batches nor an image topic, or several image topics.
    """
    specs: list[NodeSpec] = []
    wait_topics: list[str] = []
    if bag is not None:
        topics = dict(bag_topics) if bag_topics is not None else bag_topic_types(bag)
        has_batches = IMAGE_BATCH in topics
        has_outputs = BACKBONE_OUTPUT in topics
        images = sorted(t for t, ty in topics.items() if ty in (IMAGE_TYPE, "sensor_msgs/Image"))
        infos = sorted(t for t, ty in topics.items() if ty in (CAMERA_INFO_TYPE, "sensor_msgs/CameraInfo"))
        if not has_batches:
            if not images:
                raise ValueError(f"bag: {str(bag)!r} has no {IMAGE_BATCH} and no {IMAGE_TYPE} topic "
                                 f"(topics: {sorted(topics)})")
            if len(images) > 1:
                raise ValueError(f"bag: {str(bag)!r} has several image topics {images}; replay one with "
                                 "geocond play --topics and run the nodes by hand")
            cam_info = infos[0] if len(infos) == 1 else ""
            specs.append(NodeSpec("batcher", ("--image-topic", images[0], "--camera-info-topic", cam_info),
                                  params=(("input_reliable", True),)))
            wait_topics.append(images[0])
        else:
            wait_topics.append(IMAGE_BATCH)
        if has_outputs:
            wait_topics.append(BACKBONE_OUTPUT)
        run_frontend = frontend and not has_outputs
    else:
        specs.append(NodeSpec("batcher"))
        run_frontend = frontend
    if run_frontend:
        specs.append(NodeSpec("frontend"))
    specs.append(NodeSpec("predictor"))
    if assessor:
        specs.append(NodeSpec("assessor"))
    specs.append(NodeSpec("pose_graph", ("--journal", str(journal)) if journal else ()))
    if record is not None:
        specs.append(NodeSpec("recorder", ("--output", str(record), "--topic", *RECORD_TOPICS),
                              stop_last=True, output_flag="--output"))
    if managed:
        specs = [NodeSpec(s.name, (*s.args, "--managed"), (*s.params, ("autostart", bool(autostart))), managed=True)
                 if s.name in MANAGED_NODES else s for s in specs]
    if bag is not None:
        args = ["--bag", str(bag), "--wait-for-subscribers", "1", "--wait-topics", *wait_topics]
        if rate is not None:
            args += ["--rate", repr(float(rate))]
        if loop:
            args += ["--loop"]
        specs.append(NodeSpec("bag_player", tuple(args), restart=False, oneshot=True, start_after_ready=True))
    return specs


def to_launch_nodes(specs: Iterable[NodeSpec], config: str | Path, *, respawn_delay: float = 2.0) -> list[Any]:
    """``launch_ros.actions.Node`` actions for ``specs`` (a real ROS 2 install: ``launch_ros`` needed)."""
    from launch_ros.actions import Node

    out = []
    for s in specs:
        params: list[Any] = [str(config)] + ([dict(s.params)] if s.params else [])
        out.append(Node(package="geocond_ros", executable=s.executable, name=s.name, output="screen",
                        arguments=s.argv(), parameters=params, respawn=s.restart and not s.oneshot,
                        respawn_delay=respawn_delay))
    return out
