"""One batch's messages -> reliability -> messages: shared by the predictor node and ``geocond eval BAG``.

:func:`assess_batch` converts an ``ImageBatch`` and its ``BackboneOutput`` (rclpy messages, or
rosbags-deserialised ones) to core objects, runs :func:`geocond_core.control.decisions.assess` and, by
the refinement mode, bundle adjustment; :func:`edge_array_message` and :func:`markers_message`
build the outputs, and :func:`edge_array_cdr` writes the edge array straight to CDR (what the
predictor publishes: the same message, without building P nested rclpy messages).
:func:`edges_from_message` reads an ``EdgeReliabilityArray`` back into arrays (for evaluation of
recorded output).
"""

from __future__ import annotations

import array
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

from geocond_core.errors import InputError
from geocond_core.learn.features import FEATURE_NAMES
from geocond_core.learn.head import GeoCondModel
from geocond_core.prediction import Prediction
from geocond_core.control.covariance import uses_ba_covariance  # re-exported: the nodes' import
from geocond_core.control.decisions import PRUNE, REFINE, REQUEST_VIEWS, DecisionPolicy, EdgeAssessment, assess
from geocond_ros.conversions import (MessageError, backbone_output_to_prediction, covariance_from_uncertainty,
                                     edge_frame_ids, image_batch_to_arrays, transform_to_matrix)

__all__ = ["BatchInputError", "BatchResult", "assess_batch", "assess_prediction", "decision_policy", "edge_array_message", "edge_array_cdr", "markers_message",
           "edges_from_message", "edge_covariances", "resolve_covariance_model", "uses_ba_covariance",
           "covariance_source", "announce_refinement", "record_refinement", "refinement_summary"]


class BatchInputError(InputError):
    """The batch's messages cannot be assessed; the message names the field."""


@dataclass(frozen=True, eq=False)
class BatchResult:
    """``assessment`` of ``prediction``; ``T_refined (P,4,4)`` and ``refined (P,)``: the bundle-adjusted
    relative pose of each edge whose two frames BA placed (elsewhere the feed-forward pose, False);
    ``ba_var (P, 5)``: the bundle adjustment variances of the refined poses that were asked for
    (:func:`geocond_core.control.refine.refine_edges`'s ``covariance``; NaN elsewhere or when not asked for);
    ``refinement``: what bundle adjustment did, for diagnostics (empty when it did not run; else how many
    edges it refined and what it said, :func:`refinement_summary`); ``refinement_failed``: it ran and failed."""

    batch_id: int
    prediction: Prediction
    assessment: EdgeAssessment
    policy: DecisionPolicy
    T_refined: np.ndarray
    refined: np.ndarray
    ba_var: np.ndarray | None = None
    refinement: str = ""
    refinement_failed: bool = False


def _image_intrinsics(pred: Prediction, K_batch: np.ndarray | None, image_hw: tuple[int, int]) -> np.ndarray:
    """Intrinsics in image pixels: the batch's camera_info, else the backbone's, rescaled from its depth grid."""
    if K_batch is not None:
        return K_batch
    H, W = image_hw
    sx, sy = W / pred.W, H / pred.H
    S = np.diag([sx, sy, 1.0])
    # pixel centres at integers: x_img + 0.5 = s (x_depth + 0.5)
    S[0, 2], S[1, 2] = 0.5 * (sx - 1.0), 0.5 * (sy - 1.0)
    return S @ pred.intrinsics


def assess_batch(batch: Any, output: Any, model: GeoCondModel, policy: DecisionPolicy, refinement: str = "gated",
                 *, stride: int | None = None, ba_covariance: bool | str | None = False,
                 half_samples: int | None = None) -> BatchResult:
    """Assess one matched batch; raises :class:`BatchInputError` for bad input. ``ba_covariance``: also
    estimate these bundle adjustment variances of the refined poses (:func:`uses_ba_covariance`: ``"hessian"``,
    ``"half_sample"``, or None / False: none); ``half_samples``: the halves of the half-sample variances
    (None: :data:`geocond_core.control.half_samples.HALF_SAMPLES`)."""
    try:
        arrays = image_batch_to_arrays(batch, copy=False)  # pixels copied only to refine
        pred = backbone_output_to_prediction(output)
    except MessageError as exc:
        raise BatchInputError(str(exc)) from exc
    return _assess(arrays, pred, int(output.batch_id), model, policy, refinement, stride, ba_covariance, half_samples)


def assess_prediction(batch: Any, pred: Prediction, batch_id: int, model: GeoCondModel, policy: DecisionPolicy,
                      refinement: str = "gated", *, stride: int | None = None, ba_covariance: bool | str | None = False,
                      half_samples: int | None = None) -> BatchResult:
    """:func:`assess_batch` with the backbone's ``Prediction`` in hand (the assessor: its own pass,
    :func:`geocond_ros.conversions.as_transmitted`, so the result equals the predictor's on the
    published message); ``batch`` an ``ImageBatch`` (or a message with its fields)."""
    try:
        arrays = image_batch_to_arrays(batch, copy=False)
    except MessageError as exc:
        raise BatchInputError(str(exc)) from exc
    return _assess(arrays, pred, batch_id, model, policy, refinement, stride, ba_covariance, half_samples)


def _assess(arrays: tuple[np.ndarray, list[np.ndarray], np.ndarray | None], pred: Prediction, batch_id: int,
            model: GeoCondModel, policy: DecisionPolicy, refinement: str, stride: int | None,
            ba_covariance: bool | str | None = False, half_samples: int | None = None) -> BatchResult:
    frame_ids, images, K_batch = arrays
    if not np.array_equal(frame_ids, pred.frame_ids):
        raise BatchInputError(f"BackboneOutput.frame_ids: {pred.frame_ids.tolist()} do not match "
                              f"ImageBatch.frame_ids {frame_ids.tolist()} of batch {batch_id}")
    try:
        a = assess(pred, model, policy, stride=stride)
    except ValueError as exc:
        raise BatchInputError(f"BackboneOutput: {exc}") from exc
    T_ref, refined = a.T_ff.copy(), np.zeros(len(a.u), bool)
    ba_var = np.full((len(a.u), 5), np.nan)
    summary, failed = "", False
    if refinement == "always" or (refinement == "gated" and (a.decision == REFINE).any()):
        from geocond_core.control.refine import refine_edges

        K_img = _image_intrinsics(pred, K_batch, images[0].shape[:2])
        r = refine_edges([np.array(im, order="C") for im in images], K_img, frame_ids, a.pairs, a.T_ff,
                         covariance=ba_covariance, half_samples=half_samples)
        T_ref, refined, ba_var = r.T_refined, r.refined, r.ba_var
        summary, failed = refinement_summary(r.refined, r.message), not r.success
    return BatchResult(int(batch_id), pred, a, policy, T_ref, refined, ba_var, summary, failed)


def announce_refinement(health: Any, refinement: str) -> None:
    """``refinement_failures`` on a node's diagnostics from its configuration on (0, or the count so far after
    a reconfigure) when it refines (``refinement`` not ``"off"``); :func:`record_refinement` counts them."""
    if refinement != "off":
        health.set_value("refinement_failures", health.value("refinement_failures", "0"))


def record_refinement(health: Any, result: BatchResult) -> None:
    """A batch's bundle adjustment in a node's diagnostics (nothing when it did not run):
    ``last_refinement`` (the batch id and :attr:`BatchResult.refinement`) and ``refinement_failures``
    (the runs that failed; their edges keep the feed-forward pose)."""
    if not result.refinement:
        return
    health.set_value("last_refinement", f"batch {result.batch_id}: {result.refinement}")
    if result.refinement_failed:
        health.set_value("refinement_failures", str(int(health.value("refinement_failures", "0")) + 1))


def refinement_summary(refined: np.ndarray, message: str) -> str:
    """One line on a bundle adjustment run for diagnostics: ``"3 of 10 edges refined"``, with BA's
    ``message`` (why it failed, or that it collapsed and started again) after it."""
    text = f"{int(np.count_nonzero(refined))} of {len(refined)} edges refined"
    return f"{text}: {message}" if message else text


def decision_policy(p: Any, model: GeoCondModel) -> DecisionPolicy:
    """The predictor's :class:`~geocond_core.control.decisions.DecisionPolicy` from its parameters ``p``
    (a negative ``gate_threshold``: the checkpoint's; the failure threshold: the calibration's tau,
    else 30 deg), resolved for ``model``; the predictor and the assessor node both use it."""
    return DecisionPolicy(
        gate_threshold=float(p["gate_threshold"]) if p["gate_threshold"] >= 0 else None,
        prune_probability=float(p["prune_probability"]), prune_uncertainty=float(p["prune_uncertainty"]),
        min_parallax_deg=float(p["min_parallax_deg"]), min_covisibility=float(p["min_covisibility"]),
        gamma=float(p["gamma"]), min_trusted_edges=int(p["min_trusted_edges"]),
        capture_threshold=float(p["capture_threshold"]),
        failure_threshold_deg=float((model.calibration or {}).get("tau_deg", 30.0))).for_model(model)


def resolve_covariance_model(model_path: Any, value: str = "", head_model_id: str | None = None) -> Any:
    """The covariance model the predictor uses: ``value`` a file path; ``""``: the file beside the
    checkpoint (:func:`geocond_core.control.covariance.sidecar_path`) when it exists, else ``None``;
    ``"none"``: ``None`` (the u-derived fallback). Raises
    :class:`~geocond_core.control.covariance.CovarianceError` for a bad file or one fitted on another head."""
    from pathlib import Path

    from geocond_core.control.covariance import load_covariance_model, sidecar_path

    if value == "none":
        return None
    path = Path(value) if value else sidecar_path(model_path)
    if not value and not path.is_file():
        return None
    return load_covariance_model(path, head_model_id)


def covariance_source(covariance_model: Any) -> str:
    """What the edges' covariances are, for a node's diagnostics: ``"u-derived fallback"`` (no model),
    ``"learned"``, or ``"learned; refined edges: bundle adjustment's half-sample variances"`` / ``"...:
    bundle adjustment's Hessian"`` (its ``ba_source``, when it has ``ba_scales``)."""
    if covariance_model is None:
        return "u-derived fallback"
    kind = uses_ba_covariance(covariance_model)
    if kind is None:
        return "learned"
    return "learned; refined edges: bundle adjustment's " + ("half-sample variances" if kind == "half_sample"
                                                             else "Hessian")


def edge_covariances(result: BatchResult, covariance_model: Any = None) -> np.ndarray:
    """``(P, 36)`` row-major covariances of the recommended poses (refined when refined), ROS order.

    With a :class:`~geocond_core.control.covariance.CovarianceModel`: its calibrated covariance of
    ``T_true = T_est Exp(xi)`` (bundle adjustment's variances, the model's ``ba_source``, for the refined
    edges that have ``ba_var``, when the model has ``ba_scales``); without one: the u-derived isotropic fallback
    (:func:`~geocond_ros.conversions.covariance_from_uncertainty`).
    """
    a = result.assessment
    T_rec = np.where(result.refined[:, None, None], result.T_refined, a.T_ff)
    if covariance_model is None:
        return covariance_from_uncertainty(a.u, np.linalg.norm(T_rec[:, :3, 3], axis=1))
    cov = covariance_model.covariance(a.phi, a.u, a.g, result.refined.astype(np.float64), T_rec, ba=result.ba_var)
    return cov.reshape(len(cov), 36)


def _edge_fields(result: BatchResult, covariance_model: Any = None) -> dict[str, np.ndarray]:
    """The per-edge values of a batch's ``EdgeReliabilityArray`` as arrays over its P edges (what
    :func:`edge_array_message` and :func:`edge_array_cdr` write): frame ids, the feed-forward and
    refined translations ``(P, 3)`` and quaternions ``(P, 4)`` (x, y, z, w), and the covariances
    ``(P, 36)``; raises :class:`BatchInputError` for a non-finite relative pose."""
    from geocond_core.geometry import matrix_to_quat

    a = result.assessment
    if not (np.isfinite(a.T_ff).all() and np.isfinite(result.T_refined).all()):
        raise BatchInputError(f"batch {result.batch_id}: non-finite relative pose")
    T = np.concatenate([a.T_ff, result.T_refined])  # one batched quaternion call for both
    q = matrix_to_quat(T[:, :3, :3])
    P = len(a.u)
    return {"frame_ids": a.frame_ids, "t_ff": T[:P, :3, 3], "q_ff": q[:P], "t_ref": T[P:, :3, 3], "q_ref": q[P:],
            "covariance": edge_covariances(result, covariance_model)}


def edge_array_message(header: Any, result: BatchResult, model_id: str, covariance_model: Any = None) -> Any:
    """The ``msg_defs/EdgeReliabilityArray`` of a batch; ``model_id``: :attr:`GeoCondModel.model_id`
    of the model that assessed it (a hash of the weights: compute it once per model, not per batch);
    ``covariance_model``: see :func:`edge_covariances`. :func:`edge_array_cdr` serialises the same
    message directly (what the predictor publishes)."""
    from geometry_msgs.msg import Quaternion, Transform, Vector3
    from msg_defs.msg import EdgeReliability, EdgeReliabilityArray

    a = result.assessment
    f = _edge_fields(result, covariance_model)

    def transforms(t: np.ndarray, q: np.ndarray) -> list[Any]:
        return [Transform(translation=Vector3(x=float(x[0]), y=float(x[1]), z=float(x[2])),
                          rotation=Quaternion(x=float(r[0]), y=float(r[1]), z=float(r[2]), w=float(r[3])))
                for x, r in zip(t, q)]

    ff, ref = transforms(f["t_ff"], f["q_ff"]), transforms(f["t_ref"], f["q_ref"])
    cov = f["covariance"]
    phi = a.phi.astype(np.float32)
    msg = EdgeReliabilityArray(header=header, batch_id=result.batch_id, model_id=model_id,
                               feature_names=list(FEATURE_NAMES),
                               failure_threshold_deg=float(result.policy.failure_threshold_deg))
    for k in range(len(a.u)):
        edge = EdgeReliability(
            frame_i=int(a.frame_ids[k, 0]), frame_j=int(a.frame_ids[k, 1]), ff_j_from_i=ff[k],
            refined_j_from_i=ref[k], refined=bool(result.refined[k]), uncertainty=float(a.u[k]),
            gate=float(a.g[k]), failure_probability=float(a.p_fail[k]), weight=float(a.weight[k]),
            decision=int(a.decision[k]))
        edge.features = array.array("f", phi[k].tobytes())
        edge.covariance = cov[k]
        msg.edges.append(edge)
    return msg


#: One ``EdgeReliability`` in little-endian CDR (XCDR1, as Fast DDS / rclpy write ``msg_defs``),
#: with 7 features: every field at its aligned offset (8-byte types at multiples of 8 from the
#: record start, which is itself 8-aligned in the payload: the record is 472 bytes, a multiple
#: of 8, so every record of the sequence has the same layout). Padding bytes are zero.
_EDGE_CDR = np.dtype({
    "names": ["frame_i", "frame_j", "ff_t", "ff_q", "ref_t", "ref_q", "refined", "uncertainty", "gate",
              "failure_probability", "weight", "decision", "n_features", "features", "covariance"],
    "formats": ["<u8", "<u8", ("<f8", 3), ("<f8", 4), ("<f8", 3), ("<f8", 4), "u1", "<f4", "<f4",
                "<f4", "<f4", "u1", "<u4", ("<f4", len(FEATURE_NAMES)), ("<f8", 36)],
    "offsets": [0, 8, 16, 40, 72, 96, 128, 132, 136, 140, 144, 148, 152, 156, 184],
    "itemsize": 472,
})


def _cdr_align(buf: bytearray, n: int) -> None:
    """Zero padding to a multiple of ``n`` bytes from the payload start (after the 4-byte encapsulation)."""
    buf += bytes(-(len(buf) - 4) % n)


def _cdr_string(buf: bytearray, text: str) -> None:
    data = str(text).encode("utf-8")
    _cdr_align(buf, 4)
    buf += struct.pack("<I", len(data) + 1)
    buf += data
    buf += b"\0"


def edge_array_cdr(header: Any, result: BatchResult, model_id: str, covariance_model: Any = None) -> bytes:
    """:func:`edge_array_message` serialised to CDR (the bytes ``rclpy.serialization.serialize_message``
    writes for it; a publisher sends them as they are): the per-edge records are filled as one numpy
    record array instead of building P nested rclpy messages and converting them again to publish.
    Same values and the same :class:`BatchInputError` as :func:`edge_array_message`."""
    a = result.assessment
    f = _edge_fields(result, covariance_model)
    P = len(a.u)
    rec = np.zeros(P, _EDGE_CDR)
    rec["frame_i"], rec["frame_j"] = a.frame_ids[:, 0], a.frame_ids[:, 1]
    rec["ff_t"], rec["ff_q"], rec["ref_t"], rec["ref_q"] = f["t_ff"], f["q_ff"], f["t_ref"], f["q_ref"]
    rec["refined"] = result.refined
    rec["uncertainty"], rec["gate"] = a.u, a.g
    rec["failure_probability"], rec["weight"] = a.p_fail, a.weight
    rec["decision"] = a.decision
    rec["n_features"] = len(FEATURE_NAMES)
    rec["features"] = a.phi
    rec["covariance"] = f["covariance"]
    buf = bytearray(b"\x00\x01\x00\x00")  # CDR little endian, no options
    buf += struct.pack("<iI", int(header.stamp.sec), int(header.stamp.nanosec))
    _cdr_string(buf, header.frame_id)
    _cdr_align(buf, 8)
    buf += struct.pack("<Q", int(result.batch_id))
    _cdr_string(buf, model_id)
    _cdr_align(buf, 4)
    buf += struct.pack("<I", len(FEATURE_NAMES))
    for name in FEATURE_NAMES:
        _cdr_string(buf, name)
    _cdr_align(buf, 4)
    buf += struct.pack("<fI", float(result.policy.failure_threshold_deg), P)
    if P:
        _cdr_align(buf, 8)
        buf += rec.tobytes()
    return bytes(buf)


def markers_message(header: Any, result: BatchResult) -> Any:
    """Camera centres (spheres) and edges (lines) coloured green (w = 1) -> red (pruned)."""
    from geometry_msgs.msg import Point
    from std_msgs.msg import ColorRGBA
    from visualization_msgs.msg import Marker, MarkerArray

    from geocond_core.geometry import camera_centers

    a = result.assessment
    centres = camera_centers(result.prediction.extrinsics)
    ns = f"batch_{result.batch_id}"
    cams = Marker(header=header, ns=ns, id=0, type=Marker.SPHERE_LIST, action=Marker.ADD)
    cams.scale.x = cams.scale.y = cams.scale.z = 0.05
    cams.color = ColorRGBA(r=0.2, g=0.4, b=1.0, a=1.0)
    cams.points = [Point(x=float(c[0]), y=float(c[1]), z=float(c[2])) for c in centres]
    lines = Marker(header=header, ns=ns, id=1, type=Marker.LINE_LIST, action=Marker.ADD)
    lines.scale.x = 0.01
    for k, (i, j) in enumerate(a.pairs):
        pruned = a.decision[k] in (PRUNE, REQUEST_VIEWS)
        w = 0.0 if pruned else float(np.clip(a.weight[k], 0.0, 1.0))
        colour = ColorRGBA(r=1.0 - w, g=w, b=0.0, a=1.0)
        for idx in (i, j):
            c = centres[idx]
            lines.points.append(Point(x=float(c[0]), y=float(c[1]), z=float(c[2])))
            lines.colors.append(colour)
    return MarkerArray(markers=[cams, lines])


def edges_from_message(msg: Any, *, name: str = "EdgeReliabilityArray") -> dict[str, np.ndarray]:
    """Arrays of an ``EdgeReliabilityArray``: frame_ids (P,2), T_ff / T_refined (P,4,4), refined,
    u, g, p_fail, weight, decision, features (P,7), covariance (P,6,6) (ROS order).

    Validates what a recorded or received array may get wrong and raises
    :class:`~geocond_ros.conversions.MessageError` naming the field (``{name}.edges[k].<field>``):
    frame ids outside the int64 range of core frame ids or equal (``frame_i == frame_j``),
    transforms that are not rigid (quaternion tolerance of :mod:`geocond_ros.conversions`), a
    decision other than KEEP / REFINE / PRUNE / REQUEST_VIEWS, non-finite ``uncertainty``, a
    ``gate`` outside [0, 1], a ``weight`` that is not finite and >= 0, a ``failure_probability``
    outside [0, 1] (NaN is allowed: the model has no calibration), ``features`` not of length 7
    or not finite.
    """
    edges = list(msg.edges)
    nf = len(FEATURE_NAMES)
    ids = np.zeros((len(edges), 2), np.int64)
    for k, e in enumerate(edges):
        f = f"{name}.edges[{k}]"
        ids[k] = edge_frame_ids(e, f)
        if len(e.features) != nf:
            raise MessageError(f"{f}.features: length {len(e.features)}, expected {nf} ({', '.join(FEATURE_NAMES)})")
    out = {
        "batch_id": np.full(len(edges), int(msg.batch_id), np.int64),
        "frame_ids": ids,
        "T_ff": np.array([transform_to_matrix(e.ff_j_from_i, name=f"{name}.edges[{k}].ff_j_from_i")
                          for k, e in enumerate(edges)]).reshape(-1, 4, 4),
        "T_refined": np.array([transform_to_matrix(e.refined_j_from_i, name=f"{name}.edges[{k}].refined_j_from_i")
                               for k, e in enumerate(edges)]).reshape(-1, 4, 4),
        "refined": np.array([bool(e.refined) for e in edges], bool),
        "u": np.array([e.uncertainty for e in edges], np.float64),
        "g": np.array([e.gate for e in edges], np.float64),
        "p_fail": np.array([e.failure_probability for e in edges], np.float64),
        "weight": np.array([e.weight for e in edges], np.float64),
        "decision": np.array([int(e.decision) for e in edges], np.uint8),
        "features": np.array([list(e.features) for e in edges], np.float64).reshape(-1, nf),
        "covariance": np.array([list(e.covariance) for e in edges], np.float64).reshape(-1, 6, 6),
    }
    u, g, w, p, feats = out["u"], out["g"], out["weight"], out["p_fail"], out["features"]
    with np.errstate(invalid="ignore"):
        checks = (("uncertainty", u, ~np.isfinite(u), "is not finite"),
                  ("gate", g, ~((g >= 0) & (g <= 1)), "is not in [0, 1]"),
                  ("weight", w, ~(np.isfinite(w) & (w >= 0)), "is not finite and >= 0"),
                  ("failure_probability", p, ~(np.isnan(p) | ((p >= 0) & (p <= 1))),
                   "is not in [0, 1] (or NaN: uncalibrated)"),
                  ("features", feats, ~np.isfinite(feats).all(axis=1), "has non-finite values"))
    for field, values, bad, what in checks:
        if bad.any():
            k = int(np.argmax(bad))
            value = values[k].tolist() if values.ndim == 2 else float(values[k])
            raise MessageError(f"{name}.edges[{k}].{field}: {value} {what}")
    return out
