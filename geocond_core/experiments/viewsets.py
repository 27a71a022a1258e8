"""The pose-graph experiment: rotation averaging of independent pairwise edges over view sets.

Paper Sec. 4.5 ("Pose-graph fusion") and supp. figure "downstream": for view sets of ``N = 6``
frames, every pair is estimated *independently* (two-view geometry), the edges are fused by
rotation averaging (:mod:`geocond_core.control.posegraph`), and the median global rotation error over
all nodes of all sets is reported with a bootstrap 95% CI (sets resampled, so the interval
accounts for the nodes of one set being correlated) for:

==================  =========================================================================
``uniform``         all valid edges, equal weights (chordal + LM)
``native``          ``w = exp(-a_n s_native)``: calibrated odds, see below (chordal + LM)
``geocond``         ``w = exp(-gamma u)`` (chordal + LM)
``geocond_tree``    the minimum-total-``u`` spanning tree only
``random_tree``     a random spanning tree (seeded per set)
``gnc``             GNC-TLS, uniform weights
``gnc_geocond``     GNC-TLS with the GeoCond weights
``oracle``          ``w = 1 / (d_R^2 + 1 deg^2)`` from each edge's true rotation error
==================  =========================================================================

Weights. By default ``gamma`` is the slope ``a`` of the GeoCond Platt calibration
``P(e > tau) = sigmoid(a u + b)`` and the native score gets its own Platt slope ``a_n``, so
both weights are the calibrated odds of the edge *not* being catastrophic,
``w = (1 - p) / p`` up to a global factor (which no solver sees): the two scores are compared on
the same calibrated scale and nothing is tuned on the evaluation family. ``gamma`` can be set
explicitly (GeoCond only).

Per-pair inputs of the head (``features``):

* ``"pair"`` (default): the backbone is run on every pair as a 2-frame tuple. For the classical
  backbone a 2-frame pass *is* the two-view estimate (frame 0 anchors, frame 1 is placed from
  the essential matrix), so ``u`` describes exactly the edge that is fused, and the edge is read
  from that pass with :func:`geocond_core.learn.teachers.pairwise_edges_from_result` (identical to
  :func:`geocond_core.learn.teachers.pairwise_edges`). The head was trained on 5-frame tuples, so the
  2-frame features (notably ``native_conf``: tracks have 2 views) are a mild distribution shift.
* ``"set"``: the backbone is run once on the ``N``-frame set; ``phi``/``psi`` are those of its
  pairs (the training distribution of the head), the fused edges are the pass's independent
  two-view estimates; ``u`` then scores the multi-view pose of the pair, a proxy for its edge.

Features and matches of a set's frames are computed once and shared by all passes.
``min_inliers`` lowers the classical backbone's two-view acceptance (default 15 cheiral
inliers) so that weak, possibly catastrophic edges enter the graph, as with a feed-forward
backbone that outputs a pose for every pair; with the default the classical front-end flags
most such pairs as failed instead.

View sets: for set ``k`` a scene of ``family`` and a ``trajectory`` of ``frames_per_scene``
poses are generated with a seed derived from ``(seed, family, k)`` (distinct from the table
builder's scene seeds) and ``N`` of the poses, drawn at random and kept in trajectory order, are
rendered. Edges whose two-view estimate failed are left out of every method (weight 0); with a
backbone that never flags a pair (``backbone="classical-silent"``) the 2-frame pass's pose is the
edge whenever the two-view estimate failed, so every pair has one. Fair accounting: every method
is scored on every node of every set; a node outside the largest component of the edges a method
used counts 180 deg (:func:`geocond_core.control.posegraph.fair_rotation_errors`); the coverage within 5
and 10 deg is reported beside the median.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from geocond_core.learn.features import all_pairs, conditioning_features, pose_encoding
from geocond_core.geometry import make_se3, pose_error_deg, relative_poses, rotation_error_deg
from geocond_core.learn.head import GeoCondModel
from geocond_core.metrics import auroc, bootstrap_ci, spearman
from geocond_core.control.posegraph import random_spanning_tree, uncertainty_spanning_tree, weights_from_uncertainty
from geocond_core.evaluation.rotation_errors import COVERAGE_DEG, fair_rotation_errors
from geocond_core.experiments.scaffold import SceneSource, run_jobs, scene_seed

__all__ = ["METHODS", "FEATURE_MODES", "PairPasses", "ViewSet", "ViewSetConfig", "pairwise_passes", "set_pass", "render_view_set", "view_set_passes", "score_view_set", "method_weights", "solve_view_set", "posegraph_experiment"]

METHODS: tuple[str, ...] = ("uniform", "native", "geocond", "geocond_tree", "random_tree", "gnc", "gnc_geocond",
                            "oracle")
FEATURE_MODES = ("pair", "set")
_SEED_SALT = 7101  # keeps view-set scenes distinct from the table builder's


# --------------------------------------------------------------------------- per-pair passes
@dataclass(frozen=True, eq=False)
class PairPasses:
    """Head inputs and independent edges for ``P`` pairs of one frame set.

    Attributes:
        pairs: ``(P, 2)`` int64 frame indices ``(i, j)``, ``i < j``, within the set.
        phi: ``(P, 7)`` conditioning features; ``psi``: ``(P, 7)`` pose encoding of the pass's ``T_ij``.
        rotations: ``(P, 3, 3)`` independent two-view ``R_ij = R_j R_i^T`` (identity if not valid).
        translations: ``(P, 3)`` unit ``t_ij`` (zeros if not valid).
        valid: ``(P,)`` bool, the two-view estimate exists.
        num_inliers: ``(P,)`` int64 essential-matrix inliers; ``inlier_ratio``: ``(P,)``.
    """

    pairs: np.ndarray
    phi: np.ndarray
    psi: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray
    valid: np.ndarray
    num_inliers: np.ndarray
    inlier_ratio: np.ndarray

    @property
    def native(self) -> np.ndarray:
        """``(P,)`` native-confidence score (``phi[:, 6]``, higher = less confident)."""
        return self.phi[:, 6].copy()

    @property
    def edge_poses(self) -> np.ndarray:
        """``(P, 4, 4)`` the two-view edges ``T_ij`` with unit translation."""
        return make_se3(self.rotations, self.translations)


def _features_and_matches(backbone: Any, images: Sequence[np.ndarray], features: Sequence[Any] | None,
                          matches: Mapping[tuple[int, int], np.ndarray] | None, pairs: np.ndarray):
    feats = list(features) if features is not None else backbone.extract(list(images))
    m = dict(matches) if matches is not None else {}
    for i, j in pairs.tolist():
        if (i, j) not in m:
            m[(i, j)] = backbone.match(feats[i], feats[j])
    return feats, m


def _check_set(images: Sequence[np.ndarray], K: np.ndarray) -> tuple[int, np.ndarray]:
    S = len(images)
    if S < 2:
        raise ValueError(f"images: need at least 2 frames, got {S}")
    Km = np.asarray(K, np.float64)
    if Km.shape == (3, 3):
        Km = np.broadcast_to(Km, (S, 3, 3)).copy()
    if Km.shape != (S, 3, 3):
        raise ValueError(f"K: expected shape ({S}, 3, 3) or (3, 3), got {Km.shape}")
    return S, Km


def pairwise_passes(backbone: Any, images: Sequence[np.ndarray], K: np.ndarray, pairs: np.ndarray | None = None, *,
                    features: Sequence[Any] | None = None,
                    matches: Mapping[tuple[int, int], np.ndarray] | None = None) -> PairPasses:
    """Run a classical ``backbone`` on every pair as a 2-frame tuple (``features="pair"``).

    Args:
        backbone: a :class:`~geocond_core.backbones.classical.ClassicalBackbone`.
        images: ``S`` images ``(H, W, 3)`` uint8; ``K``: ``(S, 3, 3)`` or ``(3, 3)`` pixels.
        pairs: ``(P, 2)`` indices ``i < j`` (default all pairs).
        features / matches: optional precomputed ``backbone.extract`` / ``backbone.match``
            outputs (``{(i, j): (M, 2)}``, ``i < j``); missing matches are computed.
    """
    from geocond_core.learn.teachers import pairwise_edges_from_result

    S, Km = _check_set(images, K)
    P = all_pairs(S) if pairs is None else np.asarray(pairs, np.int64)
    if P.ndim != 2 or P.shape[1] != 2 or (P.size and (P.min() < 0 or P.max() >= S or (P[:, 0] >= P[:, 1]).any())):
        raise ValueError(f"pairs: expected (P, 2) indices i < j in [0, {S}), got shape {P.shape}")
    feats, m = _features_and_matches(backbone, images, features, matches, P)
    n = len(P)
    phi, psi = np.zeros((n, 7)), np.zeros((n, 7))
    R, t = np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 3))
    ok, n_in, ratio = np.zeros(n, bool), np.zeros(n, np.int64), np.zeros(n)
    for k, (i, j) in enumerate(P.tolist()):
        res = backbone.run([images[i], images[j]], Km[[i, j]], np.array([i, j]), features=[feats[i], feats[j]],
                           matches={(0, 1): m[(i, j)]})
        _, f = conditioning_features(res.prediction)
        phi[k] = f[0]
        psi[k] = pose_encoding(relative_poses(res.prediction.extrinsics, np.array([[0, 1]])))[0]
        e = pairwise_edges_from_result(res, np.array([[0, 1]]))
        R[k], t[k], ok[k], n_in[k], ratio[k] = e.rotations[0], e.translations[0], e.valid[0], e.num_inliers[0], \
            e.inlier_ratio[0]
        if not ok[k] and not res.prediction.lost.any():  # a silent backbone's pose is its edge
            T1 = res.prediction.extrinsics[1]
            nt = float(np.linalg.norm(T1[:3, 3]))
            R[k], t[k], ok[k] = T1[:3, :3], T1[:3, 3] / nt if nt > 0 else np.zeros(3), True
    return PairPasses(P, phi, psi, R, t, ok, n_in, ratio)


def set_pass(backbone: Any, images: Sequence[np.ndarray], K: np.ndarray, *, features: Sequence[Any] | None = None,
             matches: Mapping[tuple[int, int], np.ndarray] | None = None) -> PairPasses:
    """One backbone pass over the whole set (``features="set"``): its pairs' ``phi``/``psi``
    and its independent two-view edges (all pairs ``i < j``)."""
    from geocond_core.learn.teachers import pairwise_edges_from_result

    S, Km = _check_set(images, K)
    P = all_pairs(S)
    feats, m = _features_and_matches(backbone, images, features, matches, P)
    res = backbone.run(list(images), Km, np.arange(S), features=feats, matches=m)
    _, phi = conditioning_features(res.prediction, P)
    psi = pose_encoding(relative_poses(res.prediction.extrinsics, P))
    e = pairwise_edges_from_result(res, P)
    return PairPasses(P, phi, psi, e.rotations, e.translations, e.valid, e.num_inliers, e.inlier_ratio)


# --------------------------------------------------------------------------- view sets
@dataclass(frozen=True)
class ViewSetConfig(SceneSource):
    """What the pose-graph experiment renders and solves (stored in its ``metrics.json``)."""

    n_sets: int = 80
    n_views: int = 6
    frames_per_scene: int = 12
    features: str = "pair"
    gamma: float | None = None
    gnc_threshold_deg: float = 20.0
    n_boot: int = 1000
    min_inliers: int | None = None  # two-view acceptance of the classical backbone (None: its default, 15)
    backbone: str = "classical"  # registry name: classical or classical-silent

    def __post_init__(self) -> None:
        if self.n_sets < 1:
            raise ValueError(f"n_sets: expected >= 1, got {self.n_sets}")
        if not 3 <= self.n_views <= self.frames_per_scene:
            raise ValueError(f"need 3 <= n_views <= frames_per_scene, got {self.n_views}, {self.frames_per_scene}")
        if self.features not in FEATURE_MODES:
            raise ValueError(f"features: expected one of {FEATURE_MODES}, got {self.features!r}")
        if self.gamma is not None and not (np.isfinite(self.gamma) and self.gamma >= 0):
            raise ValueError(f"gamma: expected None or a finite value >= 0, got {self.gamma}")


@dataclass(frozen=True, eq=False)
class ViewSet:
    """One view set: ground truth, independent edges and their errors (``N`` nodes, ``P`` edges).

    ``gt_cam_from_world (N, 4, 4)``; ``frames (N,)`` positions in the rendered trajectory;
    ``rot_err``/``pose_err (P,)`` degrees of each edge vs ground truth (180 where not valid);
    ``u``/``native (P,)`` scores (``u`` NaN until :func:`score_view_set`).
    """

    index: int
    scene_seed: int
    frames: np.ndarray
    gt_cam_from_world: np.ndarray
    passes: PairPasses
    rot_err: np.ndarray
    pose_err: np.ndarray
    u: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def n_nodes(self) -> int:
        return int(len(self.frames))


def render_view_set(config: ViewSetConfig, index: int):
    """Render view set ``index``: returns ``(RenderedSequence of N frames, frame positions (N,), seed)``."""
    from geocond_core.data.synth import make_scene, render_sequence
    from geocond_core.data.synth.trajectories import make_trajectory

    seed = scene_seed(config, index, _SEED_SALT)
    scene = make_scene(config.family, seed)
    traj = make_trajectory(scene, config.trajectory, config.frames_per_scene, seed)
    frames = np.sort(np.random.default_rng(seed).choice(config.frames_per_scene, config.n_views, replace=False))
    seq = render_sequence(scene, traj.cam_from_world[frames], None, config.width, config.height, seed=seed,
                          regime=traj.regime[frames])
    return seq, frames.astype(np.int64), seed


def view_set_passes(config: ViewSetConfig, index: int, backbone: Any | None = None) -> ViewSet:
    """Render view set ``index`` and estimate its edges (``u`` not yet scored)."""
    from geocond_core.backbones import make_backbone

    if backbone is None:
        kw = {} if config.min_inliers is None else {"min_inliers": config.min_inliers}
        backbone = make_backbone(config.backbone, **kw)
    seq, frames, seed = render_view_set(config, index)
    images = list(seq.images)
    feats = backbone.extract(images)
    if config.features == "pair":
        passes = pairwise_passes(backbone, images, seq.K, features=feats)
    else:
        passes = set_pass(backbone, images, seq.K, features=feats)
    T_gt = relative_poses(seq.cam_from_world, passes.pairs)
    rot = rotation_error_deg(passes.rotations, T_gt[:, :3, :3])
    pose = pose_error_deg(passes.edge_poses, T_gt)
    rot = np.where(passes.valid, rot, 180.0)
    pose = np.where(passes.valid, np.where(np.isfinite(pose), pose, rot), 180.0)
    return ViewSet(index, seed, frames, seq.cam_from_world.copy(), passes, rot, pose,
                   np.full(len(passes.pairs), np.nan))


def _passes_job(args: tuple[ViewSetConfig, int]) -> ViewSet:
    return view_set_passes(*args)


def score_view_set(vs: ViewSet, model: GeoCondModel) -> ViewSet:
    """The view set with the head's ``u`` of every edge."""
    u = model.predict(vs.passes.phi, vs.passes.psi).uncertainty
    return replace(vs, u=u)


# --------------------------------------------------------------------------- methods
def _calibrated_weights(score: np.ndarray, slope: float, valid: np.ndarray) -> np.ndarray:
    """``exp(-slope s)`` on valid edges (0 elsewhere), normalised by its maximum (no overflow)."""
    z = slope * np.where(valid, score, 0.0)
    z = z - z[valid].min() if valid.any() else z
    return np.where(valid, weights_from_uncertainty(np.where(valid, z, np.inf), 1.0), 0.0)


def method_weights(vs: ViewSet, gamma_u: float, slope_native: float, seed: int = 0) -> dict[str, np.ndarray]:
    """Edge weights ``(P,)`` of every method of :data:`METHODS` for one scored view set (0 = left out).

    ``gamma_u``: GeoCond ``w = exp(-gamma_u u)``; ``slope_native``: native ``w = exp(-slope s)``.
    """
    if vs.u.shape != vs.rot_err.shape or np.isnan(vs.u).any():
        raise ValueError("vs.u: score the view set first (score_view_set)")
    v = vs.passes.valid
    pairs = vs.passes.pairs
    w: dict[str, np.ndarray] = {"uniform": v.astype(np.float64)}
    w["native"] = _calibrated_weights(vs.passes.native, slope_native, v)
    w["geocond"] = _calibrated_weights(vs.u, gamma_u, v)
    w["geocond_tree"] = uncertainty_spanning_tree(pairs, np.where(v, vs.u, np.inf)).astype(np.float64)
    rt = np.zeros(len(pairs))
    idx = np.flatnonzero(v)
    if idx.size:
        rt[idx] = random_spanning_tree(pairs[idx], np.random.default_rng([seed, vs.index, 3])).astype(np.float64)
    w["random_tree"] = rt
    w["gnc"] = w["uniform"]
    w["gnc_geocond"] = w["geocond"]
    w["oracle"] = np.where(v, 1.0 / (vs.rot_err**2 + 1.0), 0.0)
    return w


def solve_view_set(vs: ViewSet, weights: Mapping[str, np.ndarray], gnc_threshold_deg: float = 20.0,
                   ) -> dict[str, np.ndarray]:
    """Per-node global rotation error ``(N,)`` degrees of every method, fair accounting
    (:func:`geocond_core.control.posegraph.fair_rotation_errors` with the set as one group: a node outside
    the largest component of the method's used edges counts 180 deg)."""
    N = vs.n_nodes
    R_gt_w = np.swapaxes(vs.gt_cam_from_world[:, :3, :3], -1, -2)
    out = {}
    for name, w in weights.items():
        solver = "gnc_tls" if name.startswith("gnc") else "chordal_lm"
        out[name] = fair_rotation_errors(vs.passes.pairs, vs.passes.rotations, w, R_gt_w, np.arange(N),
                                         groups=np.zeros(N, np.int64), solver=solver,
                                         gnc_threshold_deg=gnc_threshold_deg)
    return out


def _slopes(model: GeoCondModel, calibration: Any, gamma: float | None) -> tuple[float, float]:
    a_u = float(calibration.geocond.a) if gamma is None else float(gamma)
    return a_u, float(calibration.native.a)


def posegraph_experiment(model: GeoCondModel, calibration: Any, config: ViewSetConfig = ViewSetConfig(), *,
                         workers: int = 1, progress: Callable[[str], None] | None = None,
                         view_sets: Sequence[ViewSet] | None = None) -> dict[str, Any]:
    """Run the pose-graph experiment (module docstring) and return its metrics.

    Args:
        model: the GeoCond head.
        calibration: a :class:`geocond_core.experiments.curation.FailureCalibration` (Platt slopes of ``u``
            and of the native score, fitted on the in-domain calibration split).
        config: view sets and solver settings.
        workers: processes rendering / estimating view sets in parallel.
        view_sets: precomputed (unscored) view sets, e.g. to re-solve with other weights.

    Returns:
        ``{"config", "n_sets", "n_nodes", "methods": {name: {"median", "low", "high", "mean",
        "n"}}, "ratios": {...}, "edges": {...}, "gamma_u", "slope_native", "_node_errors"}``.
    """
    say = progress or (lambda _m: None)
    if view_sets is None:
        jobs = [(config, k) for k in range(config.n_sets)]
        view_sets = list(run_jobs(_passes_job, jobs, workers, progress=say, what="view set"))
    scored = [score_view_set(vs, model) for vs in view_sets]
    gamma_u, slope_n = _slopes(model, calibration, config.gamma)
    per_method: dict[str, list[np.ndarray]] = {m: [] for m in METHODS}
    for vs in scored:
        errs = solve_view_set(vs, method_weights(vs, gamma_u, slope_n, config.seed), config.gnc_threshold_deg)
        for m in METHODS:
            per_method[m].append(errs[m])
    E = {m: np.stack(v) for m, v in per_method.items()}  # (n_sets, N)
    sets = np.arange(len(scored))

    def med(m: str) -> Callable[[np.ndarray], float]:
        return lambda idx: float(np.nanmedian(E[m][idx]))

    methods = {}
    for m in METHODS:
        ci = bootstrap_ci(med(m), sets, n_boot=config.n_boot, seed=config.seed)
        methods[m] = {"median": ci.estimate, "low": ci.low, "high": ci.high, "mean": float(np.nanmean(E[m])),
                      "n": int(np.isfinite(E[m]).sum()),
                      **{f"within_{t:g}": float(np.mean(E[m] <= t)) for t in COVERAGE_DEG},
                      "localised": float(np.mean(E[m] < 180.0))}
    ratios = {}
    for m in ("native", "geocond", "geocond_tree", "gnc", "gnc_geocond", "oracle", "random_tree"):
        ci = bootstrap_ci(lambda idx, m=m: float(np.nanmedian(E[m][idx]) / max(np.nanmedian(E["uniform"][idx]), 1e-12)),
                          sets, n_boot=config.n_boot, seed=config.seed)
        ratios[f"{m}/uniform"] = {"ratio": ci.estimate, "low": ci.low, "high": ci.high,
                                  "sets_better": float(np.mean(np.nanmedian(E[m], 1) < np.nanmedian(E["uniform"], 1))),
                                  "sets_worse": float(np.mean(np.nanmedian(E[m], 1) > np.nanmedian(E["uniform"], 1)))}
    valid = np.concatenate([vs.passes.valid for vs in scored])
    rot = np.concatenate([vs.rot_err for vs in scored])
    u = np.concatenate([vs.u for vs in scored])
    nat = np.concatenate([vs.passes.native for vs in scored])
    fail = rot > 30.0
    edges = {"n": int(valid.size), "valid_rate": float(valid.mean()),
             "rot_fail_rate_valid": float(fail[valid].mean()) if valid.any() else float("nan"),
             "median_rot_err_valid": float(np.median(rot[valid])) if valid.any() else float("nan"),
             "spearman_u_rot": spearman(u[valid], rot[valid]) if valid.sum() > 2 else float("nan"),
             "spearman_native_rot": spearman(nat[valid], rot[valid]) if valid.sum() > 2 else float("nan"),
             "auroc_u_rot30": auroc(fail[valid], u[valid]) if valid.any() else float("nan"),
             "auroc_native_rot30": auroc(fail[valid], nat[valid]) if valid.any() else float("nan")}
    n_nodes = sum(vs.n_nodes for vs in scored)
    return {"config": asdict(config), "model_id": model.model_id, "n_sets": len(scored), "n_nodes": n_nodes,
            "n_nodes_unconstrained": int(np.sum(E["uniform"] >= 180.0)), "gamma_u": gamma_u,
            "slope_native": slope_n, "methods": methods, "ratios": ratios, "edges": edges,
            "_node_errors": {m: E[m] for m in METHODS}, "_view_sets": scored}


# --------------------------------------------------------------------------- report


