"""Scoring of estimated global rotations against ground truth, every method on the same nodes.

:func:`global_rotation_error_deg` aligns the gauge on the nodes both have; :func:`fair_rotation_errors`
counts a node a method leaves unlocalised (no edge, or outside the anchored component) at
:data:`UNLOCALISED_DEG` = 180 deg; :func:`coverage_summary` reports the median over all nodes and the
fraction within :data:`COVERAGE_DEG` = 5 and 10 deg. Rotations are (N, 3, 3) world-from-camera or
camera-from-world consistently across the two inputs; angles in degrees."""

from __future__ import annotations

from typing import Literal

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from geocond_core.geometry import project_to_so3, rotation_angle_deg
from geocond_core.control.posegraph import Solver, check_edges, average_rotations

__all__ = ["global_rotation_error_deg", "fair_rotation_errors", "robust_gauge_errors", "coverage_summary", "UNLOCALISED_DEG", "COVERAGE_DEG"]


def global_rotation_error_deg(
    est: np.ndarray,
    gt: np.ndarray,
    labels: np.ndarray | None = None,
    *,
    frame: Literal["world_from_camera", "camera_from_world"] = "world_from_camera",
) -> np.ndarray:
    """Per-node rotation error ``(N,)`` in degrees after aligning the global gauge.

    For world-from-camera rotations the gauge is ``R_gt ~ G R_est``; ``G`` is the chordal
    (Frobenius L2) mean ``proj_SO(3)(sum_i R_gt,i R_est,i^T)`` (Hartley et al., IJCV 2013,
    "Rotation averaging"), and the error is ``d_R(G R_est,i, R_gt,i)``. For camera-from-world
    input (``frame="camera_from_world"``) the gauge acts on the right: ``R_gt ~ R_est G``.
    With ``labels`` ``(N,)`` every component is aligned separately (its gauge is independent)
    and nodes alone in their component get NaN (no relative information).
    """
    est = np.asarray(est, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if est.ndim != 3 or est.shape[1:] != (3, 3):
        raise ValueError(f"est: expected shape (N, 3, 3), got {tuple(est.shape)}")
    if gt.shape != est.shape:
        raise ValueError(f"gt: expected shape {tuple(est.shape)}, got {tuple(gt.shape)}")
    if frame not in ("world_from_camera", "camera_from_world"):
        raise ValueError(f"frame: expected 'world_from_camera' or 'camera_from_world', got {frame!r}")
    if frame == "camera_from_world":
        est, gt = np.swapaxes(est, -1, -2), np.swapaxes(gt, -1, -2)
    N = len(est)
    lab = np.zeros(N, dtype=np.int64) if labels is None else np.asarray(labels)
    if lab.shape != (N,):
        raise ValueError(f"labels: expected shape ({N},), got {tuple(lab.shape)}")
    out = np.full(N, np.nan)
    for c in np.unique(lab):
        m = lab == c
        if labels is not None and m.sum() < 2:
            continue
        G = project_to_so3((gt[m] @ np.swapaxes(est[m], -1, -2)).sum(0))
        out[m] = rotation_angle_deg(np.swapaxes(G @ est[m], -1, -2) @ gt[m])
    return out


#: error charged to a node a method leaves unlocalised (module docstring, "Fair accounting").
UNLOCALISED_DEG = 180.0


#: coverage thresholds (degrees): fraction of nodes whose global rotation error is within each.
COVERAGE_DEG: tuple[float, ...] = (5.0, 10.0)


def _components(n: int, idx: np.ndarray) -> np.ndarray:
    """Component label ``(n,)`` of local nodes ``0..n-1`` under edges ``idx (P, 2)``."""
    adj = sp.coo_matrix((np.ones(len(idx)), (idx[:, 0], idx[:, 1])), shape=(n, n)) if len(idx) else \
        sp.coo_matrix((n, n))
    return connected_components(adj, directed=False)[1]


def fair_rotation_errors(
    edges: np.ndarray,
    relative_rotations: np.ndarray,
    weights: np.ndarray,
    gt_world_from_camera: np.ndarray,
    node_ids: np.ndarray,
    *,
    groups: np.ndarray | None = None,
    solver: Solver = "chordal_lm",
    gnc_threshold_deg: float = 20.0,
) -> np.ndarray:
    """Per-node global rotation error ``(N,)`` degrees under the fair accounting (module docstring).

    Args:
        edges: ``(P, 2)`` node ids of *every* candidate edge (the method's weights decide which
            are used; ``w == 0`` leaves an edge out).
        relative_rotations: ``(P, 3, 3)`` ``R_ij`` (camera-from-world convention, as
            :func:`average_rotations`); ``weights``: ``(P,)`` >= 0.
        gt_world_from_camera: ``(N, 3, 3)`` ground-truth ``R_wi`` of ``node_ids``.
        node_ids: ``(N,)`` the nodes every method is scored on (must contain every edge node).
        groups: ``(N,)`` int labels of node sets localised independently (default: connected
            components of all ``edges``, so separate streams keep separate gauges).
        solver, gnc_threshold_deg: as :func:`average_rotations`.

    Returns:
        ``(N,)`` errors; :data:`UNLOCALISED_DEG` for nodes outside their group's largest used component.
    """
    e = check_edges(edges)
    nodes = np.asarray(node_ids).astype(np.int64)
    N = len(nodes)
    gt = np.asarray(gt_world_from_camera, dtype=np.float64)
    if gt.shape != (N, 3, 3):
        raise ValueError(f"gt_world_from_camera: expected shape ({N}, 3, 3), got {tuple(gt.shape)}")
    sorter = np.argsort(nodes, kind="stable")
    idx = sorter[np.searchsorted(nodes, e, sorter=sorter)] if len(e) else e
    if len(e) and not np.array_equal(nodes[idx], e):
        raise ValueError("node_ids: must contain every node of edges")
    grp = _components(N, idx) if groups is None else np.asarray(groups)
    if grp.shape != (N,):
        raise ValueError(f"groups: expected shape ({N},), got {tuple(grp.shape)}")
    out = np.full(N, UNLOCALISED_DEG)
    w = np.asarray(weights, dtype=np.float64)
    if not len(e) or not (w > 0).any():
        return out
    res = average_rotations(e, relative_rotations, w, solver=solver, node_ids=nodes,
                            gnc_threshold_deg=gnc_threshold_deg)
    for g in np.unique(grp):
        members = np.flatnonzero(grp == g)
        labels = res.labels[members]
        counts = np.bincount(labels)
        best = int(np.argmax(counts))  # ties: the lowest label = the component of the earliest node
        if counts[best] < 2:
            continue
        m = members[labels == best]
        out[m] = robust_gauge_errors(res.rotations[m], gt[m])
    return out


def robust_gauge_errors(est: np.ndarray, gt: np.ndarray, inlier_deg: float = 10.0) -> np.ndarray:
    """Per-node errors ``(n,)`` degrees of world-from-camera ``est`` vs ``gt`` ``(n, 3, 3)`` under a
    robust gauge, as a RANSAC alignment: of the candidate gauges ``G_k = R_gt,k R_est,k^T`` (one
    per node) the one with the most nodes within ``inlier_deg`` (ties: the lower median error),
    then its chordal refinement on those inliers when that keeps at least as many inliers. A chordal mean over every node (:func:`global_rotation_error_deg`) lets
    badly placed nodes tilt the gauge and charges well-placed ones for it, so a method that
    localises more frames, some wrongly, would be penalised on the frames it got right."""
    est = np.asarray(est, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if len(est) == 0:
        return np.zeros(0)
    cands = gt @ np.swapaxes(est, -1, -2)  # (n, 3, 3) candidate gauges
    errs = rotation_angle_deg(np.swapaxes(cands[:, None] @ est[None], -1, -2) @ gt[None])  # (n_cand, n)
    n_in = (errs <= inlier_deg).sum(axis=1)
    med = np.median(errs, axis=1)
    best = errs[int(np.lexsort((med, -n_in))[0])]
    inl = best <= inlier_deg
    if inl.any():
        G = project_to_so3((gt[inl] @ np.swapaxes(est[inl], -1, -2)).sum(0))
        refined = rotation_angle_deg(np.swapaxes(G @ est, -1, -2) @ gt)
        if (refined <= inlier_deg).sum() >= inl.sum():
            best = refined
    return best


def coverage_summary(errors: np.ndarray) -> dict[str, float]:
    """``{"median", "mean", "within_5", "within_10", "localised", "n"}`` of per-node errors ``(N,)``
    from :func:`fair_rotation_errors` (``localised``: fraction of nodes below :data:`UNLOCALISED_DEG`)."""
    err = np.asarray(errors, dtype=np.float64)
    if err.size == 0:
        return {"median": float("nan"), "mean": float("nan"), **{f"within_{t:g}": float("nan") for t in COVERAGE_DEG},
                "localised": float("nan"), "n": 0}
    return {"median": float(np.median(err)), "mean": float(np.mean(err)),
            **{f"within_{t:g}": float(np.mean(err <= t)) for t in COVERAGE_DEG},
            "localised": float(np.mean(err < UNLOCALISED_DEG)), "n": int(err.size)}
