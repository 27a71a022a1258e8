"""``assessor``: the edge-assessment service ``/geocond/assess_edges`` (``msg_defs/srv/AssessEdges``).

Usage::

    python -m geocond_ros.nodes.assessor [--backbone classical] [--model M.pt] [--refinement gated]
        [--ros-args -r /geocond/assess_edges:=/my/assess ...]

For loop-closure verification: a SLAM stack sends a tuple of S >= 2 frames, as images (+ CameraInfo)
or as a ``BackboneOutput`` of its own, and receives one ``EdgeReliability`` per pair. The answer is
what the frontend + predictor chain publishes for the same tuple, computed by the same code:

* images: the frontend's backbone (parameters ``backbone``, ``weights``, ``device``,
  ``backbone_options``, ``needs_intrinsics``, ``world_frame``, ``backbone_version`` as in
  :mod:`geocond_ros.nodes.frontend`, built by its :func:`~geocond_ros.nodes.frontend.build_backbone`),
  the prediction as the predictor reads it from the ``BackboneOutput`` the frontend would publish
  (:func:`~geocond_ros.conversions.as_transmitted`: the same arrays bit for bit, without writing
  and re-reading the message), then the predictor's assessment
  (:func:`geocond_ros.edges.assess_prediction`, the request standing in for the ``ImageBatch``) and
  :func:`~geocond_ros.edges.edge_array_message`, with the predictor's parameters (``model``,
  ``covariance_model``, ``refinement``, the decision policy, ``feature_stride``).
* ``backbone_output`` (non-empty ``frame_ids``): the backbone is not run. With images as well, the
  predictor's path exactly (images serve the refinement); without images
  :func:`assess_output` (the same features -> head -> decisions, nothing refined: bundle
  adjustment needs the images) -- equal to the predictor with ``refinement`` off.

Requests are served one at a time, in a callback group of their own, so ``/diagnostics`` keeps
reporting during a backbone pass. A refused request (empty request, images / camera_info /
frame_ids counts, encodings, NaN or non-pinhole intrinsics, a malformed ``backbone_output``)
answers ``success = false`` with ``message`` naming the field (``request.camera_info[1].k: ...``)
and counts as rejected; a backbone error answers ``success = false`` and counts as dropped (value
``backbone_errors``, ``last_backbone_error``). The node keeps serving after any of them.
``/diagnostics``: received = requests, published = answered with edges, latency = request in ->
answer out (inside the node), values ``last_backbone_s`` / ``last_assessment_s``, and, where bundle
adjustment ran, ``last_refinement`` / ``refinement_failures`` as the predictor's (the answer's
``message`` says what it did: ``refinement: 10 of 10 edges refined``).

Exit status: 0 after SIGINT / SIGTERM; 2 bad parameters (unknown backbone, missing weights,
refused checkpoint or covariance model).
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any, Sequence

import numpy as np

from geocond_ros.nodes import Limit, run_node
from geocond_ros.nodes import frontend as _frontend
from geocond_ros.nodes import predictor as _predictor
from geocond_ros.nodes.params import DIAGNOSTICS_PERIOD, Param, Parameters

NODE_NAME = "assessor"

_FRONTEND_PARAMS = ("backbone", "weights", "device", "backbone_options", "needs_intrinsics", "world_frame",
                    "backbone_version")
_PREDICTOR_PARAMS = ("model", "covariance_model", "refinement", "half_samples", "gate_threshold", "prune_probability",
                     "prune_uncertainty", "min_parallax_deg", "min_covisibility", "gamma", "min_trusted_edges",
                     "capture_threshold", "feature_stride", "retain_freed_memory")

#: Every parameter, declared once: the service name, then the frontend's backbone parameters and the
#: predictor's model / policy parameters (the very declarations of those nodes: same defaults, limits, flags).
SPEC = Parameters([
    Param("service_name", "/geocond/assess_edges", "Name of the msg_defs/srv/AssessEdges service (also remappable).",
          flag=True),
    *(_frontend.SPEC[k] for k in _FRONTEND_PARAMS),
    *(_predictor.SPEC[k] for k in _PREDICTOR_PARAMS),
    DIAGNOSTICS_PERIOD,
])
#: parameter -> (default, description), and the valid values checked at start-up (exit 2 naming the first bad one)
PARAMETERS: dict[str, tuple[Any, str]] = SPEC.table
LIMITS: dict[str, Limit] = SPEC.limits


def assess_output(output: Any, model: Any, policy: Any, *, stride: int | None = None,
                  name: str = "BackboneOutput") -> Any:
    """A ``BackboneOutput`` without images -> :class:`geocond_ros.edges.BatchResult` with nothing refined.

    :func:`geocond_ros.edges.assess_batch` with ``refinement="off"`` minus the ``ImageBatch`` (which
    it needs only for bundle adjustment): the same conversion, the same
    :func:`geocond_core.control.decisions.assess`. Raises
    :class:`~geocond_ros.edges.BatchInputError` naming the field (prefixed with ``name``).
    (A candidate for :mod:`geocond_ros.edges`, kept here while that module is not this node's to edit.)
    """
    from geocond_core.control.decisions import assess
    from geocond_ros.conversions import MessageError, backbone_output_to_prediction
    from geocond_ros.edges import BatchInputError, BatchResult

    try:
        pred = backbone_output_to_prediction(output, name=name)
        a = assess(pred, model, policy, stride=stride)
    except MessageError as exc:
        raise BatchInputError(str(exc)) from exc
    except ValueError as exc:
        raise BatchInputError(f"{name}: {exc}") from exc
    return BatchResult(int(output.batch_id), pred, a, policy, a.T_ff.copy(), np.zeros(len(a.u), bool))


def _request_names(text: str) -> str:
    """Error text of :func:`~geocond_ros.edges.assess_batch` (which names ``ImageBatch`` /
    ``BackboneOutput`` fields) in the request's field names."""
    return text.replace("BackboneOutput", "request.backbone_output").replace("ImageBatch", "request")


def _node_class() -> type:
    from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
    from rclpy.executors import MultiThreadedExecutor

    from geocond_core.control.decisions import REFINE
    from geocond_core.learn.head import load_checkpoint
    from geocond_ros.conversions import MessageError, as_transmitted, image_batch_to_arrays, make_header
    from geocond_ros.edges import (BatchInputError, assess_batch, assess_prediction, decision_policy, edge_array_message,
                                   announce_refinement, covariance_source, record_refinement, resolve_covariance_model,
                                   uses_ba_covariance)
    from geocond_ros.nodes.base import node_base
    from msg_defs.srv import AssessEdges

    class Assessor(node_base()):
        """The assessor node; construction builds the backbone and validates the model (raises on bad ones)."""

        NAME, PARAMETERS = NODE_NAME, SPEC

        def hardware_id(self) -> str:
            return "cpu" if self.params["device"] == "cpu" else self.params["device"]

        def health_options(self) -> dict[str, Any]:
            return {"stale_after_s": None}  # requests come when a SLAM stack has a loop to verify

        def configure(self) -> None:
            p = self.params
            name = str(p["backbone"])
            self.backbone = _frontend.build_backbone(name, _frontend.validated_weights_path(p["weights"], name),
                                                     str(p["device"]), _frontend.parse_options(p["backbone_options"]))
            self.needs_K = (not _frontend.needs_weights(name) if p["needs_intrinsics"] == "auto"
                            else p["needs_intrinsics"] == "true")
            self.model = load_checkpoint(_predictor.validated_model_path(p["model"]))
            import torch

            torch.set_num_threads(1)  # as the predictor: a 20k-parameter MLP on 10 pairs
            self.policy = decision_policy(p, self.model)
            self.model_id = self.model.model_id
            self.cov_model = resolve_covariance_model(p["model"], p["covariance_model"], self.model_id)
            self.health.set_value("backbone", name)
            self.health.set_value("model_id", self.model_id)
            self.health.set_value("covariance", covariance_source(self.cov_model))
            self.health.set_value("service", str(p["service_name"]))
            announce_refinement(self.health, p["refinement"])
            self.backbone_errors = 0
            from geocond_core.learn.features import warm_up

            warm_up()  # the compiled features kernel: loaded (or compiled, once per machine) now, not on the first batch
            if p["retain_freed_memory"]:
                from geocond_ros.memory import retain_freed_memory

                self.health.set_value("allocator", retain_freed_memory())
            self.srv = self.create_service(AssessEdges, str(p["service_name"]), self._on_request,
                                           callback_group=MutuallyExclusiveCallbackGroup())

        def on_started(self) -> None:
            # Two threads: a request (seconds of backbone) in its own callback group, /diagnostics in the
            # default group, so health keeps being reported during a backbone pass.
            self.executor_.remove_node(self)
            self.executor_.shutdown()
            self.executor_ = MultiThreadedExecutor(num_threads=2, context=self.context)
            self.executor_.add_node(self)
            self.stop.reinstall()  # the backbone's imports (pycolmap -> glog) may have taken SIGTERM

        # -- one request -------------------------------------------------------------------
        def _backbone_pass(self, req: Any) -> tuple[Any, Any, float]:
            """Run the backbone on the request's images -> (the ``Prediction`` the frontend's BackboneOutput
            carries, that message's header, seconds): :func:`~geocond_ros.conversions.as_transmitted`,
            bit for bit what the predictor reads, without writing and re-reading the message."""
            fid, images, K = image_batch_to_arrays(req, name="request")
            if K is None and self.needs_K:
                raise MessageError(f"request.camera_info: empty, but backbone {self.params['backbone']!r} needs "
                                   "the intrinsics")
            try:
                t = time.perf_counter()
                pred = self.backbone(images, K, fid)
                t = time.perf_counter() - t
                if list(pred.frame_ids) != list(fid):
                    raise ValueError(f"Prediction.frame_ids {pred.frame_ids.tolist()} != request {fid.tolist()}")
                world = self.params["world_frame"] or f"{req.header.frame_id or 'camera'}_world"
                sent = as_transmitted(pred, backbone_version=str(self.params["backbone_version"]))
            except Exception as exc:  # noqa: BLE001 - a backbone failure answers the request, never stops the node
                raise _BackboneError(f"{type(exc).__name__}: {exc}") from exc
            return sent, make_header(req.header.stamp, world), t

        def assess(self, req: Any) -> tuple[Any, float, str]:
            """``(EdgeReliabilityArray, backbone seconds, note)``; raises ``BatchInputError`` /
            ``MessageError`` naming the request's bad field, ``_BackboneError`` for a failed pass."""
            p = self.params
            given = len(req.backbone_output.frame_ids) > 0
            if not given and not len(req.images):
                raise MessageError("request: empty (no images and request.backbone_output.frame_ids empty); send "
                                   "S >= 2 images with frame_ids, or a backbone_output")
            t_bb, note = 0.0, ""
            if not given:
                pred, header, t_bb = self._backbone_pass(req)
                try:
                    result = assess_prediction(req, pred, int(req.batch_id), self.model, self.policy, p["refinement"],
                                               stride=int(p["feature_stride"]),
                                               ba_covariance=uses_ba_covariance(self.cov_model),
                                               half_samples=int(p["half_samples"]))
                except BatchInputError as exc:
                    raise BatchInputError(_request_names(str(exc))) from exc
                return self._answer(header, result, "", t_bb)
            output = req.backbone_output
            if len(req.frame_ids) and list(req.frame_ids) != list(output.frame_ids):
                raise MessageError(f"request.frame_ids: {list(req.frame_ids)} do not match "
                                   f"request.backbone_output.frame_ids {list(output.frame_ids)}")
            if len(req.images):
                try:
                    result = assess_batch(req, output, self.model, self.policy, p["refinement"],
                                          stride=int(p["feature_stride"]), ba_covariance=uses_ba_covariance(self.cov_model))
                except BatchInputError as exc:
                    raise BatchInputError(_request_names(str(exc))) from exc
            else:
                result = assess_output(output, self.model, self.policy, stride=int(p["feature_stride"]),
                                       name="request.backbone_output")
                if p["refinement"] == "always" or (p["refinement"] == "gated" and (result.assessment.decision
                                                                                   == REFINE).any()):
                    note = "refinement skipped: bundle adjustment needs the images (none sent)"
            header = make_header(output.header.stamp, output.header.frame_id)
            return self._answer(header, result, note, t_bb)

        def _answer(self, header: Any, result: Any, note: str, t_bb: float = 0.0) -> tuple[Any, float, str]:
            """The response's edges, backbone time and message (what bundle adjustment did, when it ran)."""
            record_refinement(self.health, result)
            if result.refinement:
                note = f"refinement: {result.refinement}"
            return edge_array_message(header, result, self.model_id, self.cov_model), t_bb, note

        def _on_request(self, req: Any, resp: Any) -> Any:
            t0 = time.perf_counter()
            self.health.received()
            try:
                edges, t_bb, note = self.assess(req)
            except (MessageError, BatchInputError) as exc:
                self.health.rejected(str(exc))
                resp.success, resp.message = False, str(exc)
                return resp
            except _BackboneError as exc:
                self.backbone_errors += 1
                self.health.set_value("backbone_errors", str(self.backbone_errors))
                self.health.set_value("last_backbone_error", str(exc))
                self.health.dropped(1, f"request: backbone error ({exc})")
                resp.success, resp.message = False, f"backbone error: {exc}"
                return resp
            except Exception as exc:  # noqa: BLE001 - a bug must not kill the service; count and answer it
                self.health.rejected(f"request: processing failed ({type(exc).__name__}: {exc})")
                resp.success, resp.message = False, f"processing failed: {type(exc).__name__}: {exc}"
                return resp
            dt = time.perf_counter() - t0
            resp.success, resp.message, resp.edges = True, note, edges
            resp.backbone_time, resp.assessment_time = t_bb, dt - t_bb
            self.health.published()
            self.health.record_latency(dt)
            self.health.set_value("last_backbone_s", f"{t_bb:.4f}")
            self.health.set_value("last_assessment_s", f"{dt - t_bb:.4f}")
            return resp

        def serve(self) -> int:
            while not self.stop:
                self.executor_.spin_once(timeout_sec=0.1)
                self.stop.reinstall()  # lazily imported backbone / BA code may have replaced the handlers
            return 0

    return Assessor


class _BackboneError(RuntimeError):
    """The backbone failed on a request's images (the request is answered, the node keeps serving)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The assessor's flags (all optional overrides of the ROS parameters) and ``--ros-args``."""
    SPEC.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Run the assessor with parsed ``args`` until SIGINT / SIGTERM; bad parameters exit 2."""
    return run_node(NODE_NAME, _node_class, args, SPEC.cli, start_errors=(Exception,),  # bad parameters, no backbone
                    ready=lambda n: f"backbone {n.params['backbone']}, model {n.model_id}, service "
                                    f"{n.srv.service_name}")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m geocond_ros.nodes.assessor",
                                     description="Serve msg_defs/srv/AssessEdges: per-edge reliability on request.")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
