"""Quality summary of a stream of assessed edges against ground truth (the demo's last table).

Inputs are the per-edge arrays a run produced (live from recorded ``EdgeReliabilityArray``
messages, or offline from a bag) and the ground-truth camera-from-world poses by frame id:

* uncertainty ranking: AUSE of GeoCond ``u`` and of the native-confidence feature;
* final accuracy AUC@30 of three policies: feed-forward always, BA always (reported when BA ran
  on every batch; an edge BA could not place keeps its feed-forward pose) and the gate (the
  refined pose where the decision is REFINE);
* rotation averaging: median global rotation error (degrees, gauge aligned per connected
  component) with uniform weights over every edge vs GeoCond weights (pruned edges out). An edge
  seen in several batches enters once: with GeoCond weights its lowest-uncertainty measurement,
  as in the ``pose_graph`` node; with uniform weights its first one.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from .features import FEATURE_NAMES
from .geometry import pose_error_deg
from .metrics import auc, ause
from .posegraph import average_rotations, global_rotation_error_deg
from .reliability import PRUNE, REFINE, REQUEST_VIEWS

__all__ = ["edge_errors", "summarize_run", "rotation_averaging_errors"]


def edge_errors(frame_ids: np.ndarray, T: np.ndarray, gt: Mapping[int, np.ndarray]) -> np.ndarray:
    """Pose error (degrees) ``(P,)`` of relative poses ``T (P,4,4)`` of pairs ``frame_ids (P,2)``."""
    T_gt = np.stack([gt[int(j)] @ np.linalg.inv(gt[int(i)]) for i, j in frame_ids])
    return pose_error_deg(T, T_gt)


def _best_per_pair(frame_ids: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Index of the lowest-u occurrence of every unordered pair (first one on ties)."""
    best: dict[tuple[int, int], int] = {}
    for k, (i, j) in enumerate(frame_ids.tolist()):
        key = (min(i, j), max(i, j))
        if key not in best or u[k] < u[best[key]]:
            best[key] = k
    return np.array(sorted(best.values()), np.int64)


def rotation_averaging_errors(frame_ids: np.ndarray, R: np.ndarray, weights: np.ndarray,
                              gt: Mapping[int, np.ndarray], u: np.ndarray) -> float:
    """Median global rotation error (deg) of weighted averaging; ``weights == 0`` edges are out."""
    keep = _best_per_pair(frame_ids, np.where(weights > 0, u, np.inf))
    keep = keep[weights[keep] > 0]
    if len(keep) == 0:
        return float("nan")
    nodes = np.array(sorted({int(n) for n in frame_ids[keep].ravel()}), np.int64)
    res = average_rotations(frame_ids[keep], R[keep], weights[keep], node_ids=nodes)
    gt_wc = np.stack([gt[int(n)][:3, :3].T for n in res.node_ids])
    err = global_rotation_error_deg(res.rotations, gt_wc, labels=res.labels)
    return float(np.nanmedian(err))


def summarize_run(edges: Mapping[str, np.ndarray], gt: Mapping[int, np.ndarray]) -> dict:
    """The run's quality summary from edge arrays (keys of :func:`geocond_ros.edges.edges_from_message`:
    frame_ids, T_ff, T_refined, refined, u, weight, decision, features) and ground truth by frame id."""
    fid, u = edges["frame_ids"], edges["u"]
    e_ff = edge_errors(fid, edges["T_ff"], gt)
    native = edges["features"][:, FEATURE_NAMES.index("native_conf")]
    out: dict = {"n_edges": int(len(u)), "n_batches": int(len(np.unique(edges["batch_id"]))),
                 "decisions": {name: int((edges["decision"] == c).sum())
                               for c, name in enumerate(("KEEP", "REFINE", "PRUNE", "REQUEST_VIEWS"))},
                 "median_err_ff": float(np.median(e_ff)),
                 "ause": {"geocond": float(ause(e_ff, u)), "native": float(ause(e_ff, native))}}
    refined = edges["refined"]
    e_ref = np.where(refined, edge_errors(fid, edges["T_refined"], gt), e_ff)
    gate = np.where((edges["decision"] == REFINE) & refined, e_ref, e_ff)
    out["auc30"] = {"ff": float(auc(e_ff, 30)), "gate": float(auc(gate, 30))}
    batches = edges["batch_id"]
    if all(refined[batches == b].any() for b in np.unique(batches)):  # BA ran on every batch
        out["auc30"]["ba"] = float(auc(e_ref, 30))
    R = edges["T_ff"][:, :3, :3]
    pruned = np.isin(edges["decision"], (PRUNE, REQUEST_VIEWS))
    out["rotation_averaging_median_deg"] = {
        "uniform": rotation_averaging_errors(fid, R, np.ones(len(u)), gt, np.zeros(len(u))),
        "geocond": rotation_averaging_errors(fid, R, np.where(pruned, 0.0, edges["weight"]), gt, u),
    }
    return out
