"""``frontend``: ``msg_defs/ImageBatch`` -> backbone -> ``msg_defs/BackboneOutput``.

Usage::

    python -m geocond_ros.nodes.frontend [--backbone classical] [--weights W] [--device cpu]
        [--ros-args -p backbone_options:='{"max_keypoints": 1024}' ...]

Each batch is converted (:func:`geocond_ros.conversions.image_batch_to_arrays`), run through the
backbone, and the resulting :class:`~geocond_core.prediction.Prediction` is published as a
``BackboneOutput`` (:func:`geocond_ros.conversions.prediction_to_backbone_output`) with the
batch's ``batch_id`` and stamp, ``header.frame_id`` = ``world_frame`` (default
``'<batch frame_id>_world'``: the backbone's world is anchored on the batch's first camera) and
``inference_time`` = wall seconds of the backbone call.

Backbones (``backbone`` parameter): built by ``geocond_core.backbones.make_backbone(name,
weights=..., **backbone_options)`` when that registry exists, else ``classical``
(:class:`~geocond_core.backbones.classical.ClassicalBackbone`) only. ``weights`` is validated at
start-up: never a URL, an existing local file or checkpoint folder, and required by every
backbone except ``classical``. Nothing is downloaded.

Work happens outside the subscription callback: received batches wait in a bounded queue
(``queue_size``; when full the oldest waiting batch is dropped and counted) and are processed one
at a time between executor spins, so ``/diagnostics`` keeps reporting during long inferences.
``/diagnostics``: received = batches taken, published = outputs, rejected = batches that fail
validation (the field is named, e.g. ``ImageBatch.images: 2 images for 3 frame_ids``), dropped =
batches lost to the queue, to gaps in the batch ids (samples lost upstream) or to backbone errors
(also counted in the value ``backbone_errors``, with ``last_backbone_error``); latency = receive ->
publish; value ``queued`` = batches accepted and not finished (the supervisor's drain test). The
node keeps running after any of them.

Exit status: 0 after SIGINT / SIGTERM; 2 bad parameters (unknown backbone, missing weights).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any, Callable, Sequence

from geocond_ros.nodes import Limit, run_node
from geocond_ros.nodes.params import AUTOSTART, DIAGNOSTICS_PERIOD, MANAGED, QOS_DEPTH, Param, Parameters

NODE_NAME = "frontend"
CLASSICAL = "classical"

#: Every parameter, declared once (rclpy declaration, start-up validation and command-line flag).
SPEC = Parameters([
    Param("backbone", CLASSICAL, "Backbone adapter name (geocond_core.backbones registry), e.g. classical, vggt.",
          flag=True),
    Param("weights", "", "Local checkpoint file (or folder) of a learned backbone; validated at start-up, never a URL.",
          flag=True),
    Param("device", "cpu", "Torch device of learned backbones (ignored by classical).", flag=True),
    Param("backbone_options", "{}", "JSON object of extra keyword arguments for the backbone constructor.",
          flag=True, metavar="JSON"),
    Param("needs_intrinsics", "auto", "Reject batches without camera_info: auto (classical: yes), true or false.",
          Limit(choices=("auto", "true", "false"))),
    Param("input_topic", "/geocond/image_batch", "Input msg_defs/ImageBatch topic.", flag=True),
    Param("output_topic", "/geocond/backbone_output", "Output msg_defs/BackboneOutput topic.", flag=True),
    Param("world_frame", "", "header.frame_id of the outputs ('' = '<batch frame_id>_world')."),
    Param("backbone_version", "", "backbone_version written into the outputs."),
    QOS_DEPTH(10, "KEEP_LAST depth of the reliable input and output."),
    Param("queue_size", 4, "Batches waiting for the backbone; when full the oldest is dropped (counted).",
          Limit(1, 100_000), flag=True),
    DIAGNOSTICS_PERIOD,
    MANAGED,
    AUTOSTART,
])
#: parameter -> (default, description), and the valid values checked at start-up (exit 2 naming the first bad one)
PARAMETERS: dict[str, tuple[Any, str]] = SPEC.table
LIMITS: dict[str, Limit] = SPEC.limits


def needs_weights(backbone: str) -> bool:
    """Whether ``backbone`` needs a checkpoint (the registry's ``needs_weights``; without the registry:
    all but classical). ``ValueError`` for a name the registry does not know."""
    try:
        from geocond_core.backbones import BACKBONES
    except ImportError:
        return backbone != CLASSICAL
    spec = BACKBONES.get(str(backbone).strip().lower())
    if spec is None:
        raise ValueError(f"backbone: unknown {backbone!r}; expected one of {tuple(BACKBONES)}")
    return bool(spec.needs_weights)


def validated_weights_path(value: str, backbone: str) -> Path | None:
    """The ``weights`` parameter: ``None`` when empty and not required, else an existing local path.

    Required by every backbone that :func:`needs_weights` (all but ``classical``). Raises
    ``ValueError`` (URL, unknown backbone, missing but required) or ``FileNotFoundError`` (no such
    file or folder).
    """
    text = str(value).strip()
    if "://" in text:
        raise ValueError(f"weights: {text!r} is a URL; only local checkpoint files are loaded (nothing is downloaded)")
    if not text:
        if needs_weights(backbone):
            raise ValueError(f"weights: backbone {backbone!r} needs a local checkpoint file (-p weights:=PATH)")
        return None
    path = Path(text).expanduser()
    if not path.exists():
        raise FileNotFoundError(f"weights: checkpoint {str(path)!r} does not exist")
    return path


def parse_options(text: str) -> dict[str, Any]:
    """``backbone_options`` JSON text -> keyword arguments (``ValueError`` names the parameter)."""
    try:
        opts = json.loads(text or "{}")
    except json.JSONDecodeError as exc:
        raise ValueError(f"backbone_options: not valid JSON ({exc})") from None
    if not isinstance(opts, dict):
        raise ValueError(f"backbone_options: must be a JSON object, got {type(opts).__name__}")
    return opts


def build_backbone(name: str, weights: Path | None, device: str = "cpu",
                   options: dict[str, Any] | None = None) -> Callable[..., Any]:
    """A backbone callable ``(images, intrinsics, frame_ids) -> Prediction``.

    Raises ``ValueError`` for an unknown name or bad options and
    ``geocond_core.backbones.BackboneUnavailableError`` when a model's package or weights are missing.
    """
    opts = dict(options or {})
    try:
        from geocond_core.backbones import make_backbone  # the registry, when present
    except ImportError:
        make_backbone = None
    if make_backbone is not None:
        if needs_weights(name):  # learned models take a torch device; classical / classical-silent do not
            opts.setdefault("device", device)
        return make_backbone(name, weights=None if weights is None else str(weights), **opts)
    if name == CLASSICAL:
        from geocond_core.backbones.classical import ClassicalBackbone

        try:
            return ClassicalBackbone(**opts)
        except TypeError as exc:
            raise ValueError(f"backbone_options: {exc}") from None
    raise ValueError(f"backbone: {name!r} is not available here (no geocond_core.backbones.make_backbone "
                     f"registry; only {CLASSICAL!r})")


def _node_class(managed: bool = False) -> type:
    """The node class; ``managed``: a lifecycle node (:mod:`geocond_ros.nodes.base`)."""
    from rclpy.serialization import deserialize_message

    from geocond_ros.conversions import (MessageError, image_batch_to_arrays, make_header,
                                         prediction_to_backbone_output)
    from geocond_ros.nodes.base import node_base
    from geocond_ros.qos import batch_qos, output_qos
    from msg_defs.msg import BackboneOutput, ImageBatch

    class Frontend(node_base(managed)):
        """The front-end node; configure builds the backbone (``ValueError`` / ``FileNotFoundError``): at
        construction, or managed at the configure transition (deactivate runs the queued batches first)."""

        NAME, PARAMETERS = NODE_NAME, SPEC

        def hardware_id(self) -> str:
            return "cpu" if self.params["device"] == "cpu" else self.params["device"]

        def configure(self) -> None:
            p = self.params
            name = str(p["backbone"])
            weights = validated_weights_path(p["weights"], name)
            self.backbone = build_backbone(name, weights, str(p["device"]), parse_options(p["backbone_options"]))
            self.needs_K = not needs_weights(name) if p["needs_intrinsics"] == "auto" else p["needs_intrinsics"] == "true"
            self.health.set_value("backbone", name)
            self.backbone_errors = 0
            self.pub = self.create_publisher(BackboneOutput, p["output_topic"], output_qos(int(p["qos_depth"])))
            self.create_subscription(ImageBatch, p["input_topic"], self._on_batch, batch_qos(int(p["qos_depth"])),
                                     raw=True)
            self._decode = lambda data: deserialize_message(data, ImageBatch)

        def prepare(self) -> None:
            self.queue: deque[tuple[bytes, float]] = deque()
            self.last_batch_id: int | None = None

        def drain(self) -> None:
            while self.queue:  # the service call waits: its reply means every accepted batch is published
                self._step()

        def release(self) -> None:
            self.backbone = None

        def on_started(self) -> None:
            self.stop.reinstall()  # the backbone's imports (pycolmap -> glog) may have taken SIGTERM

        def _on_batch(self, data: bytes) -> None:
            self.health.received()
            if len(self.queue) >= int(self.params["queue_size"]):
                self.queue.popleft()
                self.health.dropped(1, f"queue full ({self.params['queue_size']} batches): oldest waiting batch "
                                       "dropped")
            self.queue.append((bytes(data), time.perf_counter()))
            self.health.set_value("queued", str(len(self.queue)))

        def _count_gap(self, batch_id: int) -> None:
            last = self.last_batch_id
            if last is not None and batch_id > last + 1:
                self.health.dropped(batch_id - last - 1, f"batch ids {last + 1}..{batch_id - 1} never arrived")
            self.last_batch_id = batch_id

        def process(self, data: bytes, t0: float) -> bool:
            """Run one serialised batch; returns whether an output was published."""
            try:
                msg = self._decode(data)
            except Exception as exc:  # noqa: BLE001 - malformed CDR
                self.health.rejected(f"ImageBatch: undecodable CDR ({exc})")
                return False
            self._count_gap(int(msg.batch_id))
            try:
                fid, images, K = image_batch_to_arrays(msg)
                if K is None and self.needs_K:
                    raise MessageError(f"ImageBatch.camera_info: empty, but backbone {self.params['backbone']!r} "
                                       "needs the intrinsics")
            except MessageError as exc:
                self.health.rejected(exc)
                return False
            try:
                t_inf = time.perf_counter()
                pred = self.backbone(images, K, fid)
                t_inf = time.perf_counter() - t_inf
                if list(pred.frame_ids) != list(fid):
                    raise ValueError(f"Prediction.frame_ids {pred.frame_ids.tolist()} != batch {fid.tolist()}")
                world = self.params["world_frame"] or f"{msg.header.frame_id or 'camera'}_world"
                out = prediction_to_backbone_output(pred, int(msg.batch_id), make_header(msg.header.stamp, world),
                                                    t_inf, backbone_version=str(self.params["backbone_version"]))
            except Exception as exc:  # noqa: BLE001 - a backbone failure must not stop the node
                self.backbone_errors += 1
                self.health.set_value("backbone_errors", str(self.backbone_errors))
                self.health.set_value("last_backbone_error", f"batch {msg.batch_id}: {type(exc).__name__}: {exc}")
                self.health.dropped(1, f"batch {msg.batch_id}: backbone error ({type(exc).__name__}: {exc})")
                return False
            self.pub.publish(out)
            self.health.published()
            self.health.record_latency(time.perf_counter() - t0)
            self.health.set_value("last_batch", str(msg.batch_id))
            self.health.set_value("last_inference_s", f"{t_inf:.3f}")
            return True

        def serve(self) -> int:
            while not self.stop:
                self.executor_.spin_once(timeout_sec=0.0 if self.queue else 0.1)
                if self.queue and not self.stop:
                    self._step()
            return 0

        def _step(self) -> None:
            """Process the oldest waiting batch."""
            data, t0 = self.queue.popleft()
            self.health.set_value("queued", str(len(self.queue) + 1))  # waiting + this one
            self.process(data, t0)
            self.health.set_value("queued", str(len(self.queue)))
            self.stop.reinstall()  # lazily imported backbone code may have replaced them

    return Frontend


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The front-end's flags (all optional overrides of the ROS parameters) and ``--ros-args``."""
    SPEC.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Run the front-end with parsed ``args`` until SIGINT / SIGTERM; returns the exit status."""
    return run_node(NODE_NAME, _node_class, args, SPEC.cli, start_errors=(Exception,),  # bad parameters, no backbone
                    ready=lambda n: f"backbone {n.params['backbone']}, {n.params['input_topic']} -> "
                                    f"{n.params['output_topic']}")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m geocond_ros.nodes.frontend",
                                     description="Run a backbone on ImageBatch messages -> BackboneOutput.")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
