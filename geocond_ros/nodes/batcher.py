"""``batcher``: a live camera stream (sensor_msgs/Image + CameraInfo) -> ``msg_defs/ImageBatch``.

Usage::

    python -m geocond_ros.nodes.batcher [--image-topic /camera/image_raw] [--batch-size 5]
        [--stride 2] [--keyframe-policy motion --min-motion 4] [--ros-args ...]

Pipeline per received image (in arrival order):

1. **Validation** (:func:`geocond_ros.conversions.image_to_array`): colour encodings only
   (``rgb8``, ``bgr8``, ``rgba8``, ``bgra8``, ``mono8``), sides in ``1..MAX_IMAGE_DIM``,
   ``step`` / ``len(data)`` consistent, and the size of the stream (the first accepted image sets
   it; ``size_reset_count`` consecutive images of one new size restart the stream at that size).
   A bad image is rejected and counted on ``/diagnostics`` with the field named
   (e.g. ``Image.encoding: unknown encoding 'yuv422'``); it consumes no frame id.
2. **Intrinsics** (``camera_info_topic`` non-empty): ``camera_info_match`` = ``stamp`` takes the
   CameraInfo with the image's exact stamp; ``latest`` the most recent one; ``stamp_or_latest``
   (default) the exact one when already received, else the most recent. An image with no usable
   CameraInfo waits (FIFO, order kept) up to ``camera_info_timeout`` seconds, then is dropped
   (counted). CameraInfo messages are validated on arrival (``k`` a pinhole with fx, fy > 0, size
   equal to the images' when set). ``camera_info_topic`` = ``''``: batches carry no camera_info.
3. **Keyframe policy** (``keyframe_policy``): ``all``; ``every_k`` (every ``keyframe_every``-th
   valid frame, the first included); ``motion`` (a frame becomes a keyframe when the mean
   absolute grey-level difference, 0..255, between its ``motion_thumbnail``-pixel-wide grey
   thumbnail and the last keyframe's is at least ``min_motion`` -- a cheap image-difference proxy
   of pixel motion; the first frame is a keyframe).
4. **Frame ids**: keyframe ``n`` (0-based, counted since start) gets frame id
   ``first_frame_id + n`` (a running counter, stream-wide unique).
5. **Batching**: batch ``b`` holds keyframes ``b * stride .. b * stride + S - 1``
   (``S = batch_size``): ``stride < S`` gives overlapping batches, ``stride = S`` disjoint ones,
   ``stride > S`` skips keyframes between batches. Batch ids count from ``first_batch_id``.
   With ``eviction_policy`` set (a name of :data:`geocond_core.experiments.streaming.POLICY_NAMES`, options
   in ``eviction_options`` JSON), keyframes go instead into a bounded
   :class:`geocond_core.experiments.streaming.FrameBuffer` of capacity S: when it overflows the policy evicts
   one frame, and the buffer (arrival order) is published as a batch when it first fills and then
   after every ``stride`` further keyframes (``fifo`` reproduces the plain window for
   ``stride <= S``). Score policies read the edge scores of buffered pairs from the predictor's
   ``edges_topic`` (``msg_defs/EdgeReliabilityArray``): ``u`` = uncertainty, ``p_geocond`` =
   calibrated failure probability, ``weight``, and every feature by its ``feature_names`` entry;
   a frame without scored edges is never preferred, no scores at all evicts the oldest.

Output ``ImageBatch``: ``header.stamp`` = newest frame's stamp, ``header.frame_id`` = the
``frame_id`` parameter or the images' frame id; the images are the received messages as they
came (``rgb8`` / ``bgr8`` / ``mono8``; ``rgba8`` / ``bgra8`` are converted to ``rgb8``), each with
its own header, and their CameraInfo messages.

QoS: the camera subscriptions are best effort by default (``input_reliable`` false), which matches
both reliable and best-effort camera drivers; the batch publisher is reliable with bounded depth
(:func:`geocond_ros.qos.batch_qos`). ``/diagnostics``: received = images + camera infos taken,
published = batches, rejected = invalid images / camera infos, dropped = images that got no
CameraInfo in time or overflowed the wait queue; values ``keyframes``, ``batches``,
``last_frame_id``, ``image_size``, ``size_changes``, ``pending`` (and ``edges_observed``, ``evicted`` with an
eviction policy; edge arrays count as received). Warns after ``stale_after`` seconds without input.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from geocond_core.control.keyframes import KEYFRAME_POLICIES, KeyframeSelector
from geocond_core.control.windows import BatchWindow, EvictionWindow
from geocond_ros.nodes import Limit, run_node
from geocond_ros.nodes.params import DIAGNOSTICS_PERIOD, QOS_DEPTH, Param, Parameters

NODE_NAME = "batcher"
CAMERA_INFO_MATCHES = ("stamp", "latest", "stamp_or_latest")

#: Every parameter, declared once (rclpy declaration, start-up validation and command-line flag).
SPEC = Parameters([
    Param("image_topic", "/camera/image_raw", "Input sensor_msgs/Image topic.", flag=True),
    Param("camera_info_topic", "/camera/camera_info",
          "Input sensor_msgs/CameraInfo topic ('' = none: batches carry no camera_info).", flag=True),
    Param("batch_topic", "/geocond/image_batch", "Output msg_defs/ImageBatch topic.", flag=True),
    Param("batch_size", 5, "Frames per batch S (>= 2).", Limit(2, 1000), flag=("--batch-size", "-S")),
    Param("stride", 2, "Keyframes between the first frames of consecutive batches (>= 1; < batch_size overlaps).",
          Limit(1, 1000), flag=True),
    Param("keyframe_policy", "all", "Which valid frames become keyframes: all, every_k or motion.",
          Limit(choices=KEYFRAME_POLICIES), flag=True),
    Param("keyframe_every", 1, "every_k: keep every k-th valid frame (the first one included).",
          Limit(1, 1_000_000), flag=True),
    Param("min_motion", 4.0, "motion: minimum mean absolute grey-level difference (0..255) between the thumbnails "
                             "of a frame and of the last keyframe.", Limit(0.0, 255.0), flag=True),
    Param("motion_thumbnail", 64, "motion: width in pixels of the grey thumbnails compared.", Limit(4, 4096)),
    Param("eviction_policy", "", "'' = sliding window with stride; else a bounded buffer of batch_size frames with "
                                 "this geocond_core.experiments.streaming eviction policy (uncertainty, native, fusion, overlap, "
                                 "uniform, reservoir, fifo).", flag=True),
    Param("eviction_options", "{}", "JSON object of keyword arguments of the eviction policy (e.g. {\"k\": 3})."),
    Param("edges_topic", "/geocond/edges",
          "Input msg_defs/EdgeReliabilityArray topic: edge scores for eviction policies."),
    Param("camera_info_match", "stamp_or_latest", "CameraInfo for an image: stamp (exact stamp), latest, or "
                                                  "stamp_or_latest (exact when already received, else latest).",
          Limit(choices=CAMERA_INFO_MATCHES)),
    Param("camera_info_timeout", 0.5, "Seconds an image waits for its CameraInfo before it is dropped.",
          Limit(0, 86_400)),
    Param("first_frame_id", 0, "Frame id of the first keyframe (ids count up from it).", Limit(0, None), flag=True),
    Param("first_batch_id", 0, "Batch id of the first batch (ids count up from it).", Limit(0, None), flag=True),
    Param("frame_id", "", "header.frame_id of the batches ('' = the images' frame_id)."),
    Param("input_reliable", False, "Subscribe to the camera with reliable QoS (default best effort: matches any "
                                   "camera driver)."),
    Param("input_depth", 10, "KEEP_LAST depth of the camera subscriptions.", Limit(1, 100_000)),
    QOS_DEPTH(10, "KEEP_LAST depth of the reliable ImageBatch publisher."),
    Param("size_reset_count", 10, "Consecutive images of one new size that restart the stream at that size "
                                  "(0 = never: other sizes are always rejected).", Limit(0, 1_000_000)),
    Param("stale_after", 5.0, "Seconds without input before /diagnostics warns (0 = never).", Limit(0, 86_400)),
    DIAGNOSTICS_PERIOD,
])
#: parameter -> (default, description), and the valid values checked at start-up (exit 2 naming the first bad one)
PARAMETERS: dict[str, tuple[Any, str]] = SPEC.table
LIMITS: dict[str, Limit] = SPEC.limits


@dataclass
class _Pending:
    msg: Any          # the Image to put in the batch
    rgb: np.ndarray   # (H, W, 3) uint8 RGB, for the keyframe policy
    stamp_ns: int
    since: float


def _node_class() -> type:
    from sensor_msgs.msg import CameraInfo, Image

    from geocond_ros.conversions import (COLOR_ENCODINGS, MessageError, array_to_image, camera_info_to_K,
                                         image_to_array, make_header, stamp_to_ns)
    from geocond_ros.nodes.base import node_base
    from geocond_ros.qos import batch_qos, camera_input_qos, output_qos
    from msg_defs.msg import EdgeReliabilityArray, ImageBatch

    class Batcher(node_base()):
        """The batcher node; construction validates the parameters (``ValueError`` names one)."""

        NAME, PARAMETERS = NODE_NAME, SPEC

        def hardware_id(self) -> str:
            return "camera"

        def health_options(self) -> dict[str, Any]:
            return {"stale_after_s": float(self.params["stale_after"]) or None}

        def configure(self) -> None:
            p = self.params
            if not p["image_topic"] or not p["batch_topic"]:
                raise ValueError("image_topic and batch_topic must not be empty")
            if p["eviction_policy"]:
                try:
                    options = json.loads(p["eviction_options"] or "{}")
                except json.JSONDecodeError as exc:
                    raise ValueError(f"eviction_options: not valid JSON ({exc})") from None
                if not isinstance(options, dict):
                    raise ValueError("eviction_options: must be a JSON object")
                self.window: Any = EvictionWindow(int(p["batch_size"]), int(p["stride"]), p["eviction_policy"], options)
            else:
                self.window = BatchWindow(int(p["batch_size"]), int(p["stride"]))
            self.selector = KeyframeSelector(p["keyframe_policy"], int(p["keyframe_every"]),
                                             float(p["min_motion"]), int(p["motion_thumbnail"]))
            self.pub = self.create_publisher(ImageBatch, p["batch_topic"], batch_qos(int(p["qos_depth"])))
            in_qos = camera_input_qos(int(p["input_depth"]), reliable=bool(p["input_reliable"]))
            self.create_subscription(Image, p["image_topic"], self._on_image, in_qos)
            self.use_info = bool(p["camera_info_topic"])
            if self.use_info:
                self.create_subscription(CameraInfo, p["camera_info_topic"], self._on_info, in_qos)
                self.create_timer(0.05, self._pump)
            self.edges_observed = 0
            if isinstance(self.window, EvictionWindow):
                self.create_subscription(EdgeReliabilityArray, p["edges_topic"], self._on_edges,
                                         output_qos(int(p["qos_depth"])))
            self.infos: deque[tuple[int, Any]] = deque(maxlen=64)  # (stamp ns, CameraInfo), newest last
            self.pending: deque[_Pending] = deque()
            self.size: tuple[int, int] | None = None  # (H, W) of the stream
            self._new_size: tuple[int, int] | None = None
            self._new_size_count = 0
            self.size_changes = 0
            self.keyframes = 0
            self.batch_id = int(p["first_batch_id"])

        # -- inputs ------------------------------------------------------------------------
        def _on_info(self, msg: Any) -> None:
            self.health.received()
            try:
                camera_info_to_K(msg, name="CameraInfo")
                stamp = stamp_to_ns(msg.header.stamp)
            except MessageError as exc:
                self.health.rejected(exc)
                return
            self.infos.append((stamp, msg))
            self._pump()

        def _on_edges(self, msg: Any) -> None:
            self.health.received()
            names = [str(n) for n in msg.feature_names]
            for e in msg.edges:
                scores = {"u": float(e.uncertainty), "p_geocond": float(e.failure_probability),
                          "weight": float(e.weight)}
                scores.update({n: float(v) for n, v in zip(names, e.features)})
                self.window.observe_edge(int(e.frame_i), int(e.frame_j), **scores)
                self.edges_observed += 1
            self.health.set_value("edges_observed", str(self.edges_observed))

        def _check_size(self, H: int, W: int) -> None:
            """Raise ``MessageError`` for an image of another size than the stream's (see module doc)."""
            if self.size is None:
                self.size = (H, W)
                self.health.set_value("image_size", f"{W}x{H}")
                return
            if (H, W) == self.size:
                self._new_size, self._new_size_count = None, 0
                return
            self._new_size_count = self._new_size_count + 1 if self._new_size == (H, W) else 1
            self._new_size = (H, W)
            n = int(self.params["size_reset_count"])
            if n and self._new_size_count >= n:
                old = self.size
                self.size, self._new_size, self._new_size_count = (H, W), None, 0
                self.window.reset()
                self.selector.reset()
                if self.pending:
                    self.health.dropped(len(self.pending), "image size changed: waiting images of the old size")
                    self.pending.clear()
                self.size_changes += 1
                self.health.set_value("image_size", f"{W}x{H}")
                self.health.set_value("size_changes", str(self.size_changes))
                print(f"{NODE_NAME}: image size changed from {old[1]}x{old[0]} to {W}x{H}; stream restarted",
                      flush=True)
                return
            field = "width" if W != self.size[1] else "height"
            raise MessageError(f"Image.{field}: image {W}x{H} does not match the stream's "
                               f"{self.size[1]}x{self.size[0]} "
                               f"(width x height)")

        def _on_image(self, msg: Any) -> None:
            t0 = time.perf_counter()
            self.health.received()
            try:
                if str(msg.encoding) not in COLOR_ENCODINGS:
                    raise MessageError(f"Image.encoding: {msg.encoding!r} is not a colour encoding "
                                       f"({', '.join(COLOR_ENCODINGS)})")
                rgb = image_to_array(msg, name="Image")
                stamp = stamp_to_ns(msg.header.stamp)
                self._check_size(int(rgb.shape[0]), int(rgb.shape[1]))
            except MessageError as exc:
                self.health.rejected(exc)
                return
            out = msg if msg.encoding in ("rgb8", "bgr8", "mono8") else array_to_image(rgb, "rgb8", msg.header)
            self.pending.append(_Pending(out, rgb, stamp, time.monotonic()))
            limit = max(2 * int(self.params["input_depth"]), 4)
            while len(self.pending) > limit:
                old = self.pending.popleft()
                self.health.dropped(1, f"image stamped {old.stamp_ns} ns: wait queue full (no CameraInfo)")
            self._pump()
            self.health.record_latency(time.perf_counter() - t0)

        # -- matching and batching ---------------------------------------------------------
        def _info_for(self, stamp: int) -> Any:
            mode = self.params["camera_info_match"]
            if mode != "latest":
                for s, info in reversed(self.infos):
                    if s == stamp:
                        return info
            if mode != "stamp" and self.infos:
                return self.infos[-1][1]
            return None

        def _pump(self) -> None:
            """Move resolvable images from the wait queue (in order) into the keyframe stream."""
            timeout = float(self.params["camera_info_timeout"])
            now = time.monotonic()
            while self.pending:
                head = self.pending[0]
                info = self._info_for(head.stamp_ns) if self.use_info else None
                if self.use_info and info is None:
                    if now - head.since <= timeout:
                        break
                    self.pending.popleft()
                    self.health.dropped(1, f"image stamped {head.stamp_ns} ns: no matching CameraInfo within "
                                           f"{timeout} s ({self.params['camera_info_match']})")
                    continue
                self.pending.popleft()
                if info is not None and (int(info.width), int(info.height)) not in (
                        (0, 0), (int(head.msg.width), int(head.msg.height))):
                    self.health.rejected(f"CameraInfo.width: size {info.width}x{info.height} does not match the "
                                         f"image {head.msg.width}x{head.msg.height} (width x height)")
                    continue
                self._frame(head, info)
            self.health.set_value("pending", str(len(self.pending)))

        def _frame(self, item: _Pending, info: Any) -> None:
            if not self.selector(item.rgb):
                return
            fid = int(self.params["first_frame_id"]) + self.keyframes
            self.keyframes += 1
            self.health.set_value("keyframes", str(self.keyframes))
            self.health.set_value("last_frame_id", str(fid))
            batch = self.window.add((fid, item, info), fid)
            if isinstance(self.window, EvictionWindow):
                self.health.set_value("evicted", str(self.window.evicted))
            if batch is not None:
                self._publish(batch)

        def _publish(self, frames: list[tuple[int, _Pending, Any]]) -> None:
            import array

            newest = max(frames, key=lambda f: f[1].stamp_ns)[1]
            frame_id = self.params["frame_id"] or str(newest.msg.header.frame_id)
            msg = ImageBatch(header=make_header(newest.msg.header.stamp, frame_id), batch_id=self.batch_id,
                             images=[it.msg for _, it, _ in frames],
                             camera_info=[info for _, _, info in frames] if self.use_info else [])
            msg.frame_ids = array.array("Q", [fid for fid, _, _ in frames])
            self.pub.publish(msg)
            self.health.published()
            self.health.set_value("batches", str(self.batch_id - int(self.params["first_batch_id"]) + 1))
            self.batch_id += 1

        def serve(self) -> int:
            return self.spin_until_stopped()

    return Batcher


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The batcher's flags (all optional overrides of the ROS parameters) and ``--ros-args``."""
    SPEC.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Run the batcher with parsed ``args`` until SIGINT / SIGTERM; returns the exit status."""
    def ready(node) -> str:
        p = node.params
        return (f"{p['image_topic']} -> {p['batch_topic']}, S={p['batch_size']} stride={p['stride']} "
                f"keyframes={p['keyframe_policy']}" + (f" eviction={p['eviction_policy']}" if p["eviction_policy"] else ""))

    return run_node(NODE_NAME, _node_class, args, SPEC.cli, start_errors=(ValueError,), ready=ready)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m geocond_ros.nodes.batcher",
                                     description="Group a camera stream into ImageBatch messages of S frames.")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
