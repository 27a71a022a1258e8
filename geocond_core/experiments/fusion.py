"""The full-pose fusion experiment (issue 18): rendered streams or real scenes through backbone + head, fused with
one fixed sigma, inlier-count sigmas and GeoCond covariances, compared by ATE after Sim(3)
alignment at equal coverage. The fusion itself is :mod:`geocond_core.control.fusion`."""

from __future__ import annotations

from typing import Any

import numpy as np

from geocond_core.control.edge_graph import lowest_per_pair
from geocond_core.control.fusion import GNC_CHI2, fixed_sigma_covariance, fuse, inlier_count_covariance
from geocond_core.control.gnc import inlier_thresholds
from geocond_core.geometry import camera_centers
from geocond_core.geometry.alignment import align_sim3, ate_sim3

__all__ = ["SETTINGS", "WINDOW", "STRIDE", "stream_edges", "folder_edges", "frames_edges", "window_starts",
           "setting_covariances", "coverage_scale", "fused_rotation_nees", "ate_comparison"]


#: the edge covariance settings compared by :func:`ate_comparison`
SETTINGS = ("fixed", "inliers", "geocond")
#: frames per backbone pass of a stream, and the step between passes (windows overlap by WINDOW - STRIDE)
WINDOW, STRIDE = 5, 2


def stream_edges(family: str, seed: int, head: Any, covariance_model: Any, *, n_frames: int = 16,
                 window: int = WINDOW, stride: int = STRIDE, trajectory: str = "mixed",
                 backbone: str = "classical-silent", policy: Any = None, refine: bool = False,
                 half_samples: int | None = None) -> dict[str, np.ndarray]:
    """:func:`frames_edges` of one rendered stream (``render_scene(family, n_frames, trajectory, seed)``)."""
    from geocond_core.data.synth import render_scene

    seq = render_scene(family, n_frames, trajectory, seed)
    return frames_edges(seq.images, seq.K, seq.cam_from_world, head, covariance_model, window=window, stride=stride,
                        backbone=backbone, policy=policy, refine=refine, half_samples=half_samples)


def folder_edges(path: Any, head: Any, covariance_model: Any, *, window: int = WINDOW, stride: int = STRIDE,
                 backbone: str = "classical", policy: Any = None, refine: bool = False,
                 half_samples: int | None = None) -> dict[str, np.ndarray]:
    """:func:`frames_edges` of a scene folder's frames in file order (a real scene: its photos as a stream)."""
    from geocond_core.data.scene_folder import load_scene_folder

    f = load_scene_folder(path)
    ids = f.ids
    if len(ids) < window:
        raise ValueError(f"{path}: {len(ids)} frames, fewer than the window {window}")
    images = np.stack([f.image(i) for i in ids])
    return frames_edges(images, f.intrinsics(ids), f.poses(ids), head, covariance_model, window=window,
                        stride=stride, backbone=backbone, policy=policy, refine=refine, half_samples=half_samples)


def frames_edges(images: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray, head: Any, covariance_model: Any, *,
                 window: int = WINDOW, stride: int = STRIDE, backbone: str = "classical-silent", policy: Any = None,
                 refine: bool = False, half_samples: int | None = None) -> dict[str, np.ndarray]:
    """Run ``backbone`` on overlapping windows of one stream, assess every pair with ``head``.

    ``images (N, H, W, 3)`` uint8, ``K (N, 3, 3)``, ground-truth ``cam_from_world (N, 4, 4)``; windows of
    ``window`` consecutive frames every ``stride`` frames, and one more ending at the last frame where
    the stride does not reach it. Returns per edge ``frame_ids (P,2)`` (indices
    into the stream), ``T (P,4,4)`` (the recommended pose, tuple units), ``tuple_id``, ``u``, ``weight``,
    ``decision``, ``num_inliers``, ``refined``, ``cov_geocond (P,6,6)``, and ``gt_cam_from_world
    (N,4,4)``. Without ``refine`` the recommended pose is the feed-forward one; with it a tuple with a
    REFINE edge is refined as the predictor refines it (:func:`geocond_core.control.refine.refine_edges`,
    the refined edges' covariance bundle adjustment's own where the covariance model has ``ba_scales``;
    ``half_samples``: the halves of its half-sample variances, None: the predictor's default,
    :data:`geocond_core.control.half_samples.HALF_SAMPLES`).
    """
    from geocond_core.backbones import make_backbone
    from geocond_core.control.decisions import REFINE, DecisionPolicy, assess
    from geocond_core.control.covariance import uses_ba_covariance
    from geocond_core.control.refine import refine_edges

    n_frames = len(images)
    bb = make_backbone(backbone)
    parts = []
    for k, s0 in enumerate(window_starts(n_frames, window, stride)):
        ids = np.arange(s0, s0 + window)
        pred = bb(list(images[ids]), K[ids], ids)
        a = assess(pred, head, policy or DecisionPolicy())
        ni = pred.pair_stats.get("num_inliers")
        n_inl = ni[a.pairs[:, 0], a.pairs[:, 1]] if ni is not None else np.full(len(a.u), np.nan)
        T, refined, ba_var = a.T_ff, np.zeros(len(a.u), bool), None
        if refine and (a.decision == REFINE).any():
            T, refined, ba_var, *_ = refine_edges(list(images[ids]), K[ids], ids, a.pairs, a.T_ff,
                                                  covariance=uses_ba_covariance(covariance_model),
                                                  half_samples=half_samples)
        flag = refined.astype(np.float64)
        var = covariance_model.variances(a.phi, a.u, a.g, flag, ba=ba_var)
        cov = covariance_model.covariance(a.phi, a.u, a.g, flag, T, ba=ba_var)
        parts.append({"var_geocond": var, "frame_ids": a.frame_ids.astype(np.int64), "T": T, "tuple_id": np.full(len(a.u), k),
                      "u": a.u, "weight": a.weight, "decision": a.decision, "num_inliers": n_inl.astype(np.float64),
                      "cov_geocond": cov, "phi": a.phi, "refined": refined, "p_fail": a.p_fail})
    out = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    out["gt_cam_from_world"] = np.asarray(cam_from_world, np.float64)
    return out


def window_starts(n_frames: int, window: int, stride: int) -> list[int]:
    """First frames of the windows of ``window`` consecutive frames every ``stride`` frames over a stream of
    ``n_frames``, plus one ending at the last frame where the stride does not reach it (every frame in one)."""
    if not 1 <= window <= n_frames or stride < 1:
        raise ValueError(f"need 1 <= window <= n_frames and stride >= 1, got {window}, {n_frames}, {stride}")
    starts = list(range(0, n_frames - window + 1, stride))
    return starts if starts[-1] == n_frames - window else starts + [n_frames - window]


def relative_length_std(edge_sets: list[dict[str, np.ndarray]]) -> float:
    """Std of the relative translation-length error of trusted edges once each tuple's scale is fitted to
    ground truth (least squares), fitted as the covariance blocks' scales are (the chi2(1) curve at its
    50 % and 95 % points, geometric mean; the median interval of
    :func:`geocond_core.control.covariance_fit.calibration_scale` is for 3 / 2 dof and not applied): the
    along-``t`` ``scale_std`` a consumer that estimates the tuple scales can use (measured on validation
    streams)."""
    from scipy.stats import chi2

    from geocond_core.control.decisions import KEEP, REFINE

    r = []
    for e in edge_sets:
        g = _relative_gt(e)[:, :3, 3]
        t = e["T"][:, :3, 3]
        m = (e["decision"] == KEEP) | (e["decision"] == REFINE)
        for k in np.unique(e["tuple_id"][m]):
            mk = m & (e["tuple_id"] == k)
            lam = np.sum(t[mk] * g[mk]) / max(np.sum(t[mk] * t[mk]), 1e-300)
            ng = np.linalg.norm(g[mk], axis=1)
            ok = ng > 0
            r.append((lam * np.linalg.norm(t[mk], axis=1)[ok] - ng[ok]) / ng[ok])
    r = np.concatenate(r) if r else np.zeros(0)
    if not len(r) or not np.any(r):
        return 1e-3
    c50 = np.median(r**2) / chi2.ppf(0.5, 1)
    c95 = np.quantile(r**2, 0.95) / chi2.ppf(0.95, 1)
    return float(max((c50 * c95) ** 0.25, 1e-3))


def setting_covariances(edges: dict[str, np.ndarray], setting: str,
                        scale_std: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(covariance ``(P,6,6)``, rotation-averaging weights ``(P,)``) of one of :data:`SETTINGS`:
    ``fixed`` sigma 0.05 and uniform weights; ``inliers`` sigma ``0.05 sqrt(100 / n_inliers)`` and
    weights ``1 / sigma^2``; ``geocond`` the calibrated covariances and the published weights."""
    P = len(edges["u"])
    if setting == "fixed":
        return fixed_sigma_covariance(P, 0.05), np.ones(P)
    if setting == "inliers":
        n = np.nan_to_num(edges["num_inliers"], nan=1.0)
        cov = inlier_count_covariance(n)
        return cov, 1.0 / cov[:, 0, 0]
    if setting == "geocond":
        from geocond_core.control.covariance import assemble_covariance

        cov = edges["cov_geocond"] if scale_std is None else assemble_covariance(edges["var_geocond"], edges["T"],
                                                                                 scale_std)
        return cov, np.maximum(edges["weight"], 1e-9)
    raise ValueError(f"setting: expected one of {SETTINGS}, got {setting!r}")


def _relative_gt(edges: dict[str, np.ndarray]) -> np.ndarray:
    from geocond_core.geometry import relative_pose

    g = edges["gt_cam_from_world"]
    return relative_pose(g[edges["frame_ids"][:, 0]], g[edges["frame_ids"][:, 1]])


def coverage_scale(edge_sets: list[dict[str, np.ndarray]], setting: str) -> float:
    """Global variance factor of ``setting`` that puts the median rotation NEES of the trusted edges of
    ``edge_sets`` (validation streams) at the chi2(3) median: "equal coverage" for every setting."""
    from geocond_core.control.covariance import CHI2_MEDIAN
    from geocond_core.evaluation.covariance_consistency import covariance_nees
    from geocond_core.control.decisions import KEEP, REFINE

    vals = []
    for e in edge_sets:
        cov, _ = setting_covariances(e, setting)
        m = (e["decision"] == KEEP) | (e["decision"] == REFINE)
        vals.append(covariance_nees(e["T"][m], _relative_gt(e)[m], cov[m])["rotation"])
    return float(np.median(np.concatenate(vals)) / CHI2_MEDIAN["rotation"])


def fused_rotation_nees(result: Any, gt_cam_from_world: np.ndarray) -> np.ndarray:
    """NEES ``(M,)`` of the fused rotations under the rotation block of ``result.pose_covariance`` (the
    nodes it holds but the first fused one, the gauge): ``e = Log(R_wc G R_wc_gt^T)`` about the world
    axes, with ``G`` the rotation that puts the ground truth ``gt_cam_from_world (N, 4, 4)`` (indexed by
    node id) into the solve's gauge at the first fused node. Rotation only: no scale to align, and
    ~chi2(3) when the covariances are right."""
    from geocond_core.geometry import invert_se3, so3_log

    ids = result.node_ids[result.fused]
    q = np.array([k for k in range(1, len(ids)) if int(ids[k]) in result.pose_covariance], np.int64)
    if not len(q):
        return np.zeros(0)
    R_f = invert_se3(result.cam_from_world[result.fused])[:, :3, :3]
    R_g = invert_se3(np.asarray(gt_cam_from_world, np.float64)[ids])[:, :3, :3]
    e = so3_log(R_f[q] @ np.swapaxes(R_f[0] @ R_g[0].T @ R_g[q], 1, 2))
    C = np.stack([result.pose_covariance[int(ids[k])][3:, 3:] for k in q])
    return np.einsum("ma,ma->m", e, np.linalg.solve(C, e[..., None])[..., 0])


def ate_comparison(test: list[dict[str, np.ndarray]], val: list[dict[str, np.ndarray]], *,
                   robust: str = "gnc", mode: str = "full", trusted_only: bool = True,
                   tuple_correlation: bool = True, one_per_pair: bool = False,
                   gnc_prior: bool = False) -> dict[str, Any]:
    """ATE (Sim(3)-aligned RMSE of camera centres, gt units) per stream and setting, every setting's
    covariances scaled to equal coverage on ``val`` (:func:`coverage_scale`); the same edges (KEEP /
    REFINE when ``trusted_only``) for every setting. ``"_trajectories"`` (one per stream): ``gt (N, 3)``
    camera centres and, per setting, its fused centres aligned onto them (NaN rows: frames not fused).
    Full mode also scores the fused poses' covariances: ``"fused_rotation_nees"``, per setting the
    median and chi2(3) 95 % coverage of :func:`fused_rotation_nees` over every test stream's frames,
    the same before the global test's factor (``"without_global_test"``) and the number of streams it
    scaled (and ``"{setting}_rotation_nees"``, ``"{setting}_covariance_scale"`` per stream). ``tuple_correlation``: that of
    :func:`~geocond_core.control.fusion.fuse`. Every tuple's estimate of a pair is fused, as the
    pose_graph node's full mode fuses them; ``one_per_pair`` keeps only the lowest-``u`` one of the
    pair (:func:`~geocond_core.control.edge_graph.lowest_per_pair`, the node's rotation-mode rule).
    ``gnc_prior``: the GeoCond setting's Pose3 GNC takes one threshold per edge from its ``p_fail``
    (:func:`~geocond_core.control.gnc.inlier_thresholds` around the baselines' one threshold)."""
    from scipy.stats import chi2

    from geocond_core.control.decisions import KEEP, REFINE

    scales = {s: coverage_scale(val, s) for s in SETTINGS}
    scale_std = relative_length_std(val)
    rows, trajectories = [], []
    nees: dict[str, list[np.ndarray]] = {s: [] for s in SETTINGS}
    unscaled: dict[str, list[np.ndarray]] = {s: [] for s in SETTINGS}  # the same, before the global test's factor
    for k, e in enumerate(test):
        m = ((e["decision"] == KEEP) | (e["decision"] == REFINE)) if trusted_only else np.ones(len(e["u"]), bool)
        if one_per_pair:
            keep = np.flatnonzero(m)[lowest_per_pair(e["frame_ids"][m], e["u"][m])]
            m = np.zeros_like(m)
            m[keep] = True
        gt_c = camera_centers(e["gt_cam_from_world"])
        row: dict[str, Any] = {"stream": k, "n_edges": int(m.sum())}
        traj = {"gt": gt_c}
        for s in SETTINGS:
            cov, w = setting_covariances(e, s, scale_std)
            thr = (inlier_thresholds(e["p_fail"][m], GNC_CHI2) if gnc_prior and s == "geocond" and "p_fail" in e
                   else None)
            try:
                r = fuse(e["frame_ids"][m], e["T"][m], e["tuple_id"][m], w[m], cov[m] * scales[s], mode=mode,
                         robust=robust, tuple_correlation=tuple_correlation,
                         covariance_of=np.unique(e["frame_ids"][m]) if mode == "full" else None, gnc_thresholds=thr)
                if mode == "full":
                    nees[s].append(fused_rotation_nees(r, e["gt_cam_from_world"]))
                    unscaled[s].append(nees[s][-1] * r.covariance_scale)
                    row[f"{s}_covariance_scale"] = float(r.covariance_scale)
                    row[f"{s}_rotation_nees"] = float(np.median(nees[s][-1])) if len(nees[s][-1]) else float("nan")
                ids = r.node_ids[r.fused]
                row[s] = ate_sim3(r.centres[r.fused], gt_c[ids]) if len(ids) >= 3 else float("nan")
                row[f"{s}_nodes"] = int(len(ids))
                if len(ids) >= 3:
                    traj[s] = np.full_like(gt_c, np.nan)
                    traj[s][ids] = align_sim3(r.centres[r.fused], gt_c[ids])
            except (ValueError, RuntimeError) as exc:
                row[s], row[f"{s}_nodes"], row[f"{s}_error"] = float("nan"), 0, str(exc)
        rows.append(row)
        trajectories.append(traj)
    med = {s: float(np.nanmedian([r[s] for r in rows])) for s in SETTINGS}
    mean = {s: float(np.nanmean([r[s] for r in rows])) for s in SETTINGS}
    out = {"streams": rows, "median_ate": med, "mean_ate": mean, "coverage_scales": scales, "robust": robust,
           "mode": mode, "geocond_scale_std": scale_std, "tuple_correlation": tuple_correlation,
           "one_per_pair": one_per_pair, "gnc_prior": gnc_prior,
           "_trajectories": trajectories}
    if mode == "full":
        def summary(v: list[np.ndarray]) -> dict[str, Any]:
            a = np.concatenate(v) if v else np.zeros(0)
            return {"n": int(len(a)), "median": float(np.median(a)) if len(a) else float("nan"),
                    "coverage95": float(np.mean(a <= chi2.ppf(0.95, 3))) if len(a) else float("nan")}

        out["fused_rotation_nees"] = {s: summary(nees[s]) | {
            "without_global_test": summary(unscaled[s]),
            "streams_scaled": int(sum(r.get(f"{s}_covariance_scale", 1.0) != 1.0 for r in rows))} for s in SETTINGS}
    return out
