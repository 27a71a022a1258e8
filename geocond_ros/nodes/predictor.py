"""``predictor``: ImageBatch + BackboneOutput -> per-edge reliability (EdgeReliabilityArray).

Usage::

    python -m geocond_ros.nodes.predictor [--model M.pt] [--refinement gated] [--ros-args ...]

Both inputs arrive as raw CDR and are decoded with the project's rosbags typestore (primitive
arrays become numpy views of the received bytes: one copy fewer of the 8 MB depth and
confidence maps than rclpy's message classes; ``geocond eval BAG`` decodes the same way). They
are matched by ``batch_id`` in a bounded cache (``cache_size`` batches, oldest
evicted first); a half that waits longer than ``match_timeout`` seconds is dropped. Subscription
callbacks only decode and match (so the DDS reader queues never overflow unseen); matched batches
wait in a bounded work queue (``queue_size``; when it is full the oldest waiting batch is dropped
and counted) for the worker thread. Each matched batch runs :func:`geocond_core.control.decisions.assess` (features -> head -> decisions, the same code
as ``geocond eval BAG``), optional bundle-adjustment refinement, and publishes:

* ``edges`` (``msg_defs/EdgeReliabilityArray``): every pair with u, g, calibrated failure
  probability, weight, decision, features, feed-forward and refined ``j_from_i``, covariance;
* ``edge_markers`` (``visualization_msgs/MarkerArray``): camera centres and edges coloured from
  green (weight 1) to red (pruned), in the backbone's world frame;
* ``capture_request`` (``msg_defs/CaptureRequest``) when fewer than ``min_trusted_edges`` edges
  are trusted.

Refinement (``refinement`` parameter): ``off``; ``gated`` (default) runs bundle adjustment on a
batch when some edge is REFINE; ``always`` runs it on every batch (for BA-always evaluation).
When it ran, every edge whose two frames it placed carries ``refined = true`` and its refined pose,
rescaled to the feed-forward translation length; the decision says which pose to use. When it fails
(or collapses twice, :func:`geocond_core.control.refine.bundle_adjust_tracks`) the edges keep the
feed-forward pose; ``/diagnostics`` has ``last_refinement`` (how many edges, what BA said) and
``refinement_failures``.

Bad input (a message that does not convert, non-finite values, wrong sizes) is rejected and
counted on ``/diagnostics`` with the field named; the node keeps running.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections import OrderedDict, deque
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from geocond_core.control.half_samples import HALF_SAMPLES, MIN_HALF_SAMPLES
from geocond_ros.nodes import Limit, run_node
from geocond_ros.nodes.params import AUTOSTART, DIAGNOSTICS_PERIOD, MANAGED, QOS_DEPTH, Param, Parameters

NODE_NAME = "predictor"
DEFAULT_MODEL = str(Path(__file__).resolve().parents[2] / "geocond_core" / "models" / "geocond_real.pt")

REFINEMENT_MODES = ("off", "gated", "always")
#: Every parameter, declared once (rclpy declaration, start-up validation and command-line flag).
SPEC = Parameters([
    Param("model", DEFAULT_MODEL, "GeoCond checkpoint file (.pt); validated at start-up.", flag=True),
    Param("covariance_model", "", "Edge covariance model (.cov.json from `geocond covariance fit`, fitted on this "
                                  "checkpoint); empty: <model>.cov.json beside the checkpoint when present; 'none' "
                                  "(or no such file): the u-derived isotropic fallback. Validated at start-up."),
    Param("image_batch_topic", "/geocond/image_batch", "Input msg_defs/ImageBatch topic."),
    Param("backbone_output_topic", "/geocond/backbone_output", "Input msg_defs/BackboneOutput topic."),
    Param("edges_topic", "/geocond/edges", "Output msg_defs/EdgeReliabilityArray topic."),
    Param("markers_topic", "/geocond/edge_markers", "Output visualization_msgs/MarkerArray topic."),
    Param("capture_topic", "/geocond/capture_request", "Output msg_defs/CaptureRequest topic."),
    QOS_DEPTH(10, "KEEP_LAST depth of inputs and outputs (reliable)."),
    Param("cache_size", 16, "Batches kept while waiting for their other half (oldest dropped first).",
          Limit(1, 100_000), flag=True),
    Param("queue_size", 32, "Matched batches waiting for processing (oldest dropped first when full).",
          Limit(1, 100_000)),
    Param("match_timeout", 10.0, "Seconds a half-matched batch waits before it is dropped.",
          Limit(0, 86_400, lo_open=True)),
    Param("refinement", "gated", "Bundle adjustment: off, gated (when an edge is REFINE) or always.",
          Limit(choices=REFINEMENT_MODES), flag=True),
    Param("half_samples", HALF_SAMPLES, "Halves of a refined tuple's tracks that bundle adjustment re-solves for the "
                                        "half-sample variances of its edges (when the covariance model publishes "
                                        "them; control.half_samples.HALF_SAMPLES): fewer are faster and noisier, about "
                                        "8 ms each.", Limit(MIN_HALF_SAMPLES, 1024)),
    Param("gate_threshold", -1.0, "REFINE when the gate g >= this; negative: the checkpoint's threshold (chosen on "
                                  "its validation split).", Limit(None, 1.0)),
    Param("prune_probability", 0.5, "PRUNE when the calibrated failure probability >= this.", Limit(0.0, 1.0)),
    Param("prune_uncertainty", float("inf"), "PRUNE when u >= this (used only without calibration).",
          Limit(0.0, None, lo_open=True, finite=False)),
    Param("min_parallax_deg", 1.0, "A pruned edge below this parallax becomes REQUEST_VIEWS.", Limit(0.0, 180.0)),
    Param("min_covisibility", 0.2, "A pruned edge below this co-visibility becomes REQUEST_VIEWS.", Limit(0.0, 1.0)),
    Param("gamma", 1.0, "Fusion weight w = exp(-gamma u).", Limit(0.0, 1e6), flag=True),
    Param("min_trusted_edges", 3, "Fewer trusted (KEEP/REFINE) edges in a batch -> CaptureRequest.",
          Limit(0, 1_000_000)),
    Param("capture_threshold", 0.5, "CaptureRequest when the batch's mean calibrated failure probability exceeds "
                                    "this (adaptive-capture rule; a conformal threshold from `geocond control "
                                    "capture`).", Limit(0.0, 1.0)),
    Param("feature_stride", 8, "Pixel stride of the conditioning features.", Limit(1, 1024)),
    DIAGNOSTICS_PERIOD,
    Param("retain_freed_memory", True, "Keep freed heap memory for the next batch instead of returning it to the "
                                       "kernel (glibc: no page faults on reused memory; the resident size stays at "
                                       "its peak)."),
    MANAGED,
    AUTOSTART,
])
#: parameter -> (default, description), and the valid values checked at start-up (exit 2 naming the first bad one)
PARAMETERS: dict[str, tuple[Any, str]] = SPEC.table
LIMITS: dict[str, Limit] = SPEC.limits


def _node_class(managed: bool = False) -> type:
    """The node class; ``managed``: a lifecycle node (:mod:`geocond_ros.nodes.base`)."""
    from visualization_msgs.msg import MarkerArray

    from geocond_core.learn.head import load_checkpoint
    from geocond_ros.edges import decision_policy
    from geocond_ros.conversions import make_header
    from geocond_ros.nodes.base import node_base, wait_idle
    from geocond_ros.qos import output_qos
    from geocond_ros.typestore import decode_cdr, warm_up_decoder
    from msg_defs.msg import BackboneOutput, CaptureRequest, EdgeReliabilityArray, ImageBatch

    class Predictor(node_base(managed)):
        """The predictor node; configure validates the model (raises on a bad checkpoint): at construction,
        or managed at the configure transition (deactivate publishes every matched batch first)."""

        NAME, PARAMETERS = NODE_NAME, SPEC

        def health_options(self) -> dict[str, Any]:
            return {"stale_after_s": None}

        def prepare(self) -> None:
            self.cache: OrderedDict[int, dict[str, Any]] = OrderedDict()
            self.work: deque[tuple[Any, Any, float]] = deque()
            self.work_ready = threading.Condition()

        def configure(self) -> None:
            p = self.params
            self.model = load_checkpoint(validated_model_path(p["model"]))
            import torch

            torch.set_num_threads(1)  # a 20k-parameter MLP on 10 pairs: threads only add jitter
            self.policy = decision_policy(p, self.model)
            self.model_id = self.model.model_id  # a hash of the weights (0.2 ms): once, not per batch
            self.health.set_value("model_id", self.model_id)
            from geocond_ros.edges import announce_refinement, covariance_source, resolve_covariance_model

            self.cov_model = resolve_covariance_model(p["model"], p["covariance_model"], self.model_id)
            self.health.set_value("covariance", covariance_source(self.cov_model))
            announce_refinement(self.health, p["refinement"])
            if p["retain_freed_memory"]:
                from geocond_ros.memory import retain_freed_memory

                self.health.set_value("allocator", retain_freed_memory())
            qos = output_qos(int(p["qos_depth"]))
            self.pub_edges = self.create_publisher(EdgeReliabilityArray, p["edges_topic"], qos)
            self.pub_markers = self.create_publisher(MarkerArray, p["markers_topic"], qos)
            self.pub_capture = self.create_publisher(CaptureRequest, p["capture_topic"], qos)
            warm_up_decoder(ImageBatch, BackboneOutput)  # before the first message, not during it
            from geocond_core.learn.features import warm_up

            warm_up()  # the compiled features kernel: loaded (or compiled, once per machine) now, not on the first batch
            self.create_subscription(ImageBatch, p["image_batch_topic"], self._on_batch, qos, raw=True)
            self.create_subscription(BackboneOutput, p["backbone_output_topic"], self._on_output, qos, raw=True)
            self.create_timer(0.5, self._expire)

        def drain(self) -> None:
            # idle: nothing queued and the worker's batch in hand published ("queued" counts it)
            wait_idle(self.work_ready, lambda: not self.work and self.health.value("queued", "0") == "0", 300.0,
                      "the matched batches")

        def release(self) -> None:
            self.model = self.policy = self.cov_model = None
            self.health.set_value("model_id", "")
            for bid in list(self.cache):  # half-matched: their other half can no longer be taken
                self.cache.pop(bid)
                self.health.dropped(1, f"batch {bid}: cleaned up before its other half arrived")

        # -- inputs --------------------------------------------------------------------------
        def _on_batch(self, data: bytes) -> None:
            self._arrive("batch", "ImageBatch", data)

        def _on_output(self, data: bytes) -> None:
            self._arrive("output", "BackboneOutput", data)

        def _arrive(self, kind: str, type_name: str, data: bytes) -> None:
            t0 = time.perf_counter()
            self.health.received()
            try:
                msg = decode_cdr(data, f"msg_defs/msg/{type_name}")
            except Exception as exc:  # noqa: BLE001 - malformed CDR (ValueError), or anything else rosbags raises
                self.health.rejected(f"{type_name}: undecodable CDR ({exc})")
                return
            entry = self.cache.setdefault(int(msg.batch_id), {"since": time.monotonic()})
            if kind in entry:
                self.health.rejected(f"{type_name}.batch_id: duplicate batch id {msg.batch_id}")
                return
            entry[kind] = msg
            entry["t0"] = t0
            while len(self.cache) > int(self.params["cache_size"]):
                old_id, _ = self.cache.popitem(last=False)
                self.health.dropped(1, f"batch {old_id}: evicted from the match cache (cache_size)")
            if "batch" in entry and "output" in entry:
                del self.cache[int(msg.batch_id)]
                with self.work_ready:
                    if len(self.work) >= int(self.params["queue_size"]):
                        old = self.work.popleft()
                        self.health.dropped(1, f"batch {old[1].batch_id}: work queue full (queue_size), oldest dropped")
                    self.work.append((entry["batch"], entry["output"], entry["t0"]))
                    self.work_ready.notify()
                # hand the GIL to the worker now: otherwise it waits for the executor's bookkeeping
                # after this callback (about 0.8 ms of the batch's latency here; 0.2 ms with this)
                time.sleep(0)

        def _expire(self) -> None:
            now = time.monotonic()
            for bid in [b for b, e in self.cache.items() if now - e["since"] > float(self.params["match_timeout"])]:
                entry = self.cache.pop(bid)
                missing = "BackboneOutput" if "output" not in entry else "ImageBatch"
                self.health.dropped(1, f"batch {bid}: no {missing} within {self.params['match_timeout']} s")

        # -- work ----------------------------------------------------------------------------
        def _process(self, batch: Any, output: Any, t0: float) -> None:
            from geocond_ros.edges import (BatchInputError, assess_batch, edge_array_cdr, markers_message, record_refinement,
                                           uses_ba_covariance)

            try:
                result = assess_batch(batch, output, self.model, self.policy, self.params["refinement"],
                                      stride=int(self.params["feature_stride"]),
                                      ba_covariance=uses_ba_covariance(self.cov_model),
                                      half_samples=int(self.params["half_samples"]))
            except BatchInputError as exc:
                self.health.rejected(str(exc))
                return
            header = make_header(output.header.stamp, output.header.frame_id)
            # serialised directly (edge_array_cdr: the EdgeReliabilityArray's CDR, one record array),
            # not P nested rclpy messages converted again by publish
            self.pub_edges.publish(edge_array_cdr(header, result, self.model_id, self.cov_model))
            # latency = what a subscriber to the edges waits for: arrival of the batch's last half
            # -> edges published (markers and capture requests follow)
            self.health.record_latency(time.perf_counter() - t0)
            self.pub_markers.publish(markers_message(header, result))
            published = 2
            if result.assessment.request_views:
                self.pub_capture.publish(capture_message(header, result))
                published += 1
            self.health.published(published)
            self.health.set_value("last_batch", str(output.batch_id))
            self.health.set_value("last_decisions", str(result.assessment.summary()))
            record_refinement(self.health, result)

        def _worker(self) -> None:
            while True:
                with self.work_ready:
                    while not self.work and not self.stop:
                        self.work_ready.wait(0.1)
                    if not self.work:
                        return  # stopped and nothing left
                    batch, output, t0 = self.work.popleft()
                    self.health.set_value("queued", str(len(self.work) + 1))  # + the one in hand
                try:
                    self._process(batch, output, t0)
                except Exception as exc:  # noqa: BLE001 - a bug must not kill the node; count it
                    self.health.rejected(f"batch {output.batch_id}: processing failed ({type(exc).__name__}: {exc})")
                finally:
                    with self.work_ready:
                        self.health.set_value("queued", str(len(self.work)))

        def serve(self) -> int:
            worker = threading.Thread(target=self._worker, name="predictor-worker", daemon=True)
            worker.start()
            while not self.stop:
                self.executor_.spin_once(timeout_sec=0.1)
            worker.join(timeout=30.0)  # finish the batches already matched
            return 0

    def capture_message(header: Any, result: Any) -> CaptureRequest:
        a = result.assessment
        need = np.unique(a.frame_ids[~a.trusted].ravel()) if (~a.trusted).any() else np.unique(a.frame_ids.ravel())
        return CaptureRequest(header=header, batch_id=int(result.batch_id), frame_ids=[int(f) for f in need],
                              reason=f"{int(a.trusted.sum())} of {len(a.u)} edges trusted "
                                     f"(min {result.policy.min_trusted_edges})",
                              set_uncertainty=float(a.set_uncertainty))

    return Predictor


def validated_model_path(value: str) -> Path:
    """A checkpoint path parameter: a ``.pt`` file that exists (never a URL or directory)."""
    path = Path(str(value)).expanduser()
    if "://" in str(value):
        raise ValueError(f"model: {value!r} is a URL; only local checkpoint files are loaded")
    if path.suffix != ".pt":
        raise ValueError(f"model: {value!r} is not a .pt checkpoint file")
    if not path.is_file():
        raise FileNotFoundError(f"model: checkpoint {str(path)!r} does not exist")
    return path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The predictor's flags (all optional overrides of the ROS parameters) and ``--ros-args``."""
    SPEC.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Run the predictor with parsed ``args`` until SIGINT / SIGTERM; a refused model exits 2."""
    return run_node(NODE_NAME, _node_class, args, SPEC.cli, start_errors=(ValueError, FileNotFoundError),
                    ready=lambda n: f"model {n.model_id}, refinement {n.params['refinement']}")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m geocond_ros.nodes.predictor",
                                     description="Per-edge pose reliability from ImageBatch + BackboneOutput.")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
