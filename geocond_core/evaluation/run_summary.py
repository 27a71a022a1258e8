"""Quality summary of a stream of assessed edges against ground truth (the demo's last table).

Inputs are the per-edge arrays a run produced (live from recorded ``EdgeReliabilityArray``
messages, or offline from a bag), the ground-truth camera-from-world poses by frame id and,
optionally, the backbone's own "lost" flags by batch and frame (``BackboneOutput.lost``; a
feed-forward backbone never sets them):

* uncertainty ranking: AUSE of GeoCond ``u``, of the native-confidence feature and, with lost
  flags, of the *backbone flag* score (pairs with a lost frame first, then native confidence:
  :func:`backbone_flag_score`), plus the AUSE of GeoCond and native on the pairs the backbone did
  not flag (``ause_unflagged``);
* final accuracy AUC@30 of three policies: feed-forward always, BA always (reported when BA ran
  on every batch; an edge BA could not place keeps its feed-forward pose) and the gate (the
  refined pose where the decision is REFINE);
* rotation averaging with the fair accounting of :func:`geocond_core.control.posegraph.fair_rotation_errors`
  (:func:`pose_graph_comparison`): every method is scored on the same frames (every frame of an
  edge), a frame it leaves unlocalised counts 180 deg, and the coverage within 5 / 10 deg is
  reported beside the median. The edges are fused as the ``pose_graph`` node fuses them: one
  measurement per pair, the one with the method's best score (GeoCond: lowest ``u``, the node's
  rule, one implementation: :func:`geocond_core.control.edge_graph.lowest_per_pair`). GeoCond's
  methods fuse the rotation the node fuses (the refined one of a REFINE edge that was refined, else
  the feed-forward one: :func:`geocond_core.control.edge_graph.fuses_refined`); the baselines, which
  have no gate, fuse the refined rotation of every edge bundle adjustment refined (all of them when
  it ran on every batch), else the feed-forward one: the best rotation the run offers them.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from geocond_core.control.edge_graph import fuses_refined, joining_edges, lowest_per_pair
from geocond_core.learn.features import FEATURE_NAMES
from geocond_core.geometry import pose_error_deg, rotation_error_deg
from geocond_core.metrics import auc, ause
from geocond_core.evaluation.rotation_errors import coverage_summary, fair_rotation_errors
from geocond_core.control.decisions import PRUNE, REFINE, REQUEST_VIEWS

__all__ = ["POSE_GRAPH_METHODS", "POSE_GRAPH_LABELS", "backbone_flag_score", "edge_errors", "edge_lost_flags",
           "pose_graph_comparison", "pose_graph_errors",
           "summarize_run", "rotation_averaging_errors"]

#: methods of :func:`pose_graph_comparison`, in report order (``uniform_unflagged`` needs lost flags).
POSE_GRAPH_METHODS = ("uniform", "uniform_unflagged", "native", "gnc", "geocond", "geocond_gnc", "geocond_joined",
                      "geocond_soft", "oracle")
POSE_GRAPH_LABELS = {"uniform": "uniform", "uniform_unflagged": "uniform without flagged edges",
                     "native": "native-confidence weighted", "gnc": "GNC-TLS", "geocond": "GeoCond-weighted",
                     "geocond_gnc": "GeoCond weights + GNC-TLS",
                     "geocond_joined": "GeoCond, components joined", "geocond_soft": "GeoCond weights, none pruned",
                     "oracle": "oracle"}


def edge_errors(frame_ids: np.ndarray, T: np.ndarray, gt: Mapping[int, np.ndarray]) -> np.ndarray:
    """Pose error (degrees) ``(P,)`` of relative poses ``T (P,4,4)`` of pairs ``frame_ids (P,2)``."""
    T_gt = np.stack([gt[int(j)] @ np.linalg.inv(gt[int(i)]) for i, j in frame_ids])
    return pose_error_deg(T, T_gt)


def backbone_flag_score(lost: np.ndarray, native: np.ndarray) -> np.ndarray:
    """The backbone's own ranking ``(P,)``: pairs it flagged (a frame lost) first, then by native
    confidence (higher = less reliable). Lexicographic: every flagged pair scores above every
    unflagged one; without any flag it equals ``native``."""
    lost = np.asarray(lost, dtype=bool)
    s = np.asarray(native, dtype=np.float64)
    span = float(np.nanmax(s) - np.nanmin(s)) if s.size else 0.0
    return s + lost * (span + 1.0)


def edge_lost_flags(edges: Mapping[str, np.ndarray], lost: Mapping[int, Mapping[int, bool]]) -> np.ndarray:
    """``(P,)`` bool: the backbone flagged frame i or j of the edge lost in the edge's batch
    (``lost[batch_id][frame_id]``; a frame missing from the mapping counts as not flagged)."""
    out = np.zeros(len(edges["u"]), bool)
    for k, (b, (i, j)) in enumerate(zip(edges["batch_id"].tolist(), edges["frame_ids"].tolist())):
        flags = lost.get(int(b), {})
        out[k] = bool(flags.get(int(i), False) or flags.get(int(j), False))
    return out


def _oriented(frame_ids: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Edges with ``i < j`` (rotations of reversed edges transposed)."""
    flip = frame_ids[:, 0] > frame_ids[:, 1]
    return np.where(flip[:, None], frame_ids[:, ::-1], frame_ids), np.where(flip[:, None, None],
                                                                            np.swapaxes(R, -1, -2), R)


def pose_graph_comparison(frame_ids: np.ndarray, R: np.ndarray, gt: Mapping[int, np.ndarray], *, u: np.ndarray,
                          weight: np.ndarray, native: np.ndarray, lost: np.ndarray | None = None,
                          gnc_threshold_deg: float = 20.0,
                          baseline_rotations: np.ndarray | None = None) -> dict[str, dict[str, float]]:
    """``{method: coverage_summary}`` of :func:`pose_graph_errors` (same arguments)."""
    _, errs = pose_graph_errors(frame_ids, R, gt, u=u, weight=weight, native=native, lost=lost,
                                gnc_threshold_deg=gnc_threshold_deg, baseline_rotations=baseline_rotations)
    return {m: coverage_summary(e) for m, e in errs.items()}


def pose_graph_errors(frame_ids: np.ndarray, R: np.ndarray, gt: Mapping[int, np.ndarray], *, u: np.ndarray,
                      weight: np.ndarray, native: np.ndarray, lost: np.ndarray | None = None,
                      gnc_threshold_deg: float = 20.0,
                      baseline_rotations: np.ndarray | None = None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Rotation averaging of an edge stream under every method of :data:`POSE_GRAPH_METHODS`.

    Args:
        frame_ids: ``(P, 2)`` frame ids of every published edge (a pair may occur in several tuples).
        R: ``(P, 3, 3)`` their rotations ``R_ij`` (camera-from-world convention) as GeoCond's methods
            fuse them.
        baseline_rotations: ``(P, 3, 3)`` the rotations the other methods (``uniform``,
            ``uniform_unflagged``, ``native``, ``gnc``, ``oracle``) fuse; ``None``: ``R``.
        gt: ground-truth camera-from-world poses by frame id.
        u: ``(P,)`` GeoCond uncertainty; ``weight``: ``(P,)`` the published fusion weights
            (``exp(-gamma u)``, 0 for pruned edges); ``native``: ``(P,)`` native-confidence score.
        lost: optional ``(P,)`` backbone flags (adds ``uniform_unflagged``).

    Methods (one measurement per pair: the occurrence with the best value of the method's score):
    ``uniform`` every edge, weight 1, the first occurrence; ``uniform_unflagged`` the same without
    flagged edges; ``native`` weights ``exp(-c (s - min s))`` on every edge, the lowest-``s``
    occurrence, with ``c`` chosen so the spread (standard deviation) of the log-weights equals that
    of GeoCond's non-pruned log-weights (a label-free common scale; ``c = 1`` if either is
    constant); ``gnc`` GNC-TLS with uniform weights; ``geocond`` the published weights, pruned
    edges out, the lowest-``u`` occurrence (the ``pose_graph`` node's rule); ``geocond_gnc`` those
    weights with GNC-TLS; ``geocond_joined`` the ``geocond`` edges plus, from the pruned ones, the
    lowest-``u`` edges that join its connected components (:func:`~geocond_core.control.edge_graph.joining_edges`,
    weight ``exp(-u)``, at least 1e-12: a forest, so the frames ``geocond`` localises keep their estimates and the
    frames it leaves unconnected get one); ``geocond_soft`` ``w = exp(-u)`` on every edge, pruned ones included
    (weighting without the predictor's PRUNE decisions); ``oracle`` ``w = 1 / (d_R^2 + 1)`` from each edge's true rotation error,
    the lowest-error occurrence.

    Returns:
        ``(frames (N,), {method: per-frame error (N,) degrees})``, the same frames for every
        method: every frame id of ``frame_ids`` (unlocalised: 180).
    """
    fid0 = np.asarray(frame_ids, np.int64)
    fid, R = _oriented(fid0, np.asarray(R, np.float64))
    R_base = R if baseline_rotations is None else _oriented(fid0, np.asarray(baseline_rotations, np.float64))[1]
    if R_base.shape != R.shape:
        raise ValueError(f"baseline_rotations: expected shape {R.shape}, got {R_base.shape}")
    P = len(fid)
    u = np.asarray(u, np.float64)
    nodes = np.unique(fid)
    gt_wc = np.stack([np.asarray(gt[int(n)])[:3, :3].T for n in nodes])
    T_gt = np.stack([gt[int(j)][:3, :3] @ gt[int(i)][:3, :3].T for i, j in fid])
    rot_err = rotation_error_deg(R_base, T_gt)
    order = np.arange(P, dtype=np.float64)
    pruned = ~(np.asarray(weight) > 0)
    s = np.asarray(native, np.float64)
    logw = np.log(np.asarray(weight, np.float64)[~pruned]) if (~pruned).any() else np.zeros(0)
    c = float(np.std(logw) / np.std(s)) if logw.size > 1 and np.std(logw) > 0 and np.std(s) > 0 else 1.0
    plans: dict[str, tuple[np.ndarray, np.ndarray, str]] = {  # (selection score, weight, solver)
        "uniform": (order, np.ones(P), "chordal_lm"),
        "native": (s, np.exp(-c * (s - s.min())), "chordal_lm"),
        "gnc": (order, np.ones(P), "gnc_tls"),
        "geocond": (np.where(pruned, np.inf, u), np.where(pruned, 0.0, weight), "chordal_lm"),
        "geocond_gnc": (np.where(pruned, np.inf, u), np.where(pruned, 0.0, weight), "gnc_tls"),
        "geocond_soft": (u, np.exp(-(u - np.min(u))), "chordal_lm"),
        "oracle": (rot_err, 1.0 / (rot_err**2 + 1.0), "chordal_lm"),
    }
    if lost is not None:
        flagged = np.asarray(lost, bool)
        plans["uniform_unflagged"] = (np.where(flagged, np.inf, order), np.where(flagged, 0.0, 1.0), "chordal_lm")
    out: dict[str, np.ndarray] = {}
    for m in POSE_GRAPH_METHODS:
        if m not in plans and m != "geocond_joined":
            continue
        score, w, solver = plans["geocond" if m == "geocond_joined" else m]
        keep = lowest_per_pair(fid, score)
        wk = np.zeros(P)
        wk[keep] = w[keep]
        if m == "geocond_joined":  # forest edges: any positive weight gives the same estimate
            join = joining_edges(fid, keep, np.where(pruned, u, np.inf))
            wk[join] = np.maximum(np.exp(-u[join]), 1e-12)
        rotations = R if m.startswith("geocond") else R_base
        out[m] = fair_rotation_errors(fid, rotations, wk, gt_wc, nodes, solver=solver,
                                      gnc_threshold_deg=gnc_threshold_deg)
    return nodes, out


def rotation_averaging_errors(frame_ids: np.ndarray, R: np.ndarray, weights: np.ndarray,
                              gt: Mapping[int, np.ndarray], u: np.ndarray) -> float:
    """Median global rotation error (deg) of weighted averaging over every frame of ``frame_ids``
    (fair accounting: unlocalised frames count 180 deg); ``weights == 0`` edges are out, one
    measurement per pair (the lowest-``u`` one)."""
    fid, R = _oriented(np.asarray(frame_ids, np.int64), np.asarray(R, np.float64))
    nodes = np.unique(fid)
    keep = lowest_per_pair(fid, np.where(weights > 0, u, np.inf))
    w = np.zeros(len(fid))
    w[keep] = np.asarray(weights, np.float64)[keep]
    gt_wc = np.stack([np.asarray(gt[int(n)])[:3, :3].T for n in nodes])
    return float(np.median(fair_rotation_errors(fid, R, w, gt_wc, nodes)))


def summarize_run(edges: Mapping[str, np.ndarray], gt: Mapping[int, np.ndarray],
                  lost: Mapping[int, Mapping[int, bool]] | None = None) -> dict:
    """The run's quality summary from edge arrays (keys of :func:`geocond_ros.edges.edges_from_message`:
    frame_ids, T_ff, T_refined, refined, u, weight, decision, features), ground truth by frame id and
    optionally the backbone's lost flags by batch id and frame id (see the module docstring)."""
    fid, u = edges["frame_ids"], edges["u"]
    e_ff = edge_errors(fid, edges["T_ff"], gt)
    native = edges["features"][:, FEATURE_NAMES.index("native_conf")]
    out: dict = {"n_edges": int(len(u)), "n_batches": int(len(np.unique(edges["batch_id"]))),
                 "decisions": {name: int((edges["decision"] == c).sum())
                               for c, name in enumerate(("KEEP", "REFINE", "PRUNE", "REQUEST_VIEWS"))},
                 "median_err_ff": float(np.median(e_ff)),
                 "ause": {"geocond": float(ause(e_ff, u)), "native": float(ause(e_ff, native))}}
    flags = edge_lost_flags(edges, lost) if lost is not None else None
    if flags is not None:
        out["ause"]["backbone_flag"] = float(ause(e_ff, backbone_flag_score(flags, native)))
        out["n_flagged_edges"] = int(flags.sum())
        ok = ~flags
        out["ause_unflagged"] = {"n": int(ok.sum()),
                                 **({"geocond": float(ause(e_ff[ok], u[ok])),
                                     "native": float(ause(e_ff[ok], native[ok]))} if ok.sum() > 1 else {})}
    refined = edges["refined"]
    e_ref = np.where(refined, edge_errors(fid, edges["T_refined"], gt), e_ff)
    gate = np.where((edges["decision"] == REFINE) & refined, e_ref, e_ff)
    out["auc30"] = {"ff": float(auc(e_ff, 30)), "gate": float(auc(gate, 30))}
    batches = edges["batch_id"]
    if all(refined[batches == b].any() for b in np.unique(batches)):  # BA ran on every batch
        out["auc30"]["ba"] = float(auc(e_ref, 30))
    pruned = np.isin(edges["decision"], (PRUNE, REQUEST_VIEWS))
    R_ff, R_ref = edges["T_ff"][:, :3, :3], edges["T_refined"][:, :3, :3]
    R_node = np.where(fuses_refined(refined, edges["decision"])[:, None, None], R_ref, R_ff)
    ra = pose_graph_comparison(fid, R_node, gt, u=u, weight=np.where(pruned, 0.0, edges["weight"]),
                               native=native, lost=flags,
                               baseline_rotations=np.where(np.asarray(refined, bool)[:, None, None], R_ref, R_ff))
    out["rotation_averaging"] = ra
    out["rotation_averaging_median_deg"] = {m: r["median"] for m, r in ra.items()}
    out["n_frames"] = int(len(np.unique(fid)))
    return out
