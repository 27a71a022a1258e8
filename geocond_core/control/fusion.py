"""Full-pose fusion of GeoCond edges on gtsam: the global-SfM route, then a Pose3 graph with per-tuple scales.

Input: the edges of many tuples (backbone passes). Edge ``k`` joins frames ``(i, j)`` with the
recommended relative pose ``T_k = T_j inv(T_i)`` (camera-from-world ``T``, OpenCV axes), in the
units of its tuple ``tuple_id[k]`` (feed-forward backbones give translations up to one scale per
tuple), a rotation-averaging weight ``w_k >= 0`` (0: not used) and, optionally, a 6x6 covariance in
ROS order (:mod:`geocond_core.control.covariance`: ``T_true = T_est Exp(xi)``, ``xi = (rho, phi)``).

Route (:func:`fuse`):

1. **Rotation averaging** (:func:`geocond_core.control.posegraph.average_rotations`, weights ``w``) ->
   world-from-camera ``R_wi``; the largest connected component of the used edges is fused. With
   ``robust="gnc"`` this step is robust too (``rotation_solver`` ``"gnc_tls"`` unless given): a
   gross rotation left in by a least-squares averaging bends every rotation, the directions built
   on them and the Pose3 graph's start, and GNC then spends its iterations (and inlier weights) on
   the damage (``benchmarks/bench_fusion.py``, 5 % outlier edges).
2. **Translation directions** in the world frame: camera ``i``'s centre seen from camera ``j`` is
   ``t_k`` in camera-j axes, so ``c_i - c_j`` points along ``R_wj t_k``
   (:func:`world_directions`).
3. **1DSfM outlier filtering** (``gtsam.MFAS`` over ``n_projections`` projection directions
   drawn from the measurements with ``seed``; an edge whose mean outlier weight reaches
   ``mfas_threshold`` is dropped; Wilson & Snavely, ECCV 2014).
4. **Translation recovery** (``gtsam.TranslationRecovery``, Unit3 factors with isotropic
   ``sigma_dir`` per edge, started from the linear cross-product solution :func:`linear_centres`)
   -> camera centres up to a global similarity.
5. **Pose3 graph with the published covariances, each tuple's scale a variable**: one factor per
   inlier edge on world-from-camera poses and the tuple's log-scale
   (:func:`geocond_core.control.scaled_between.scaled_between_factor`: at a fixed scale ``s`` it is
   ``BetweenFactorPose3(j, i, T_k')`` with ``T_k'`` = ``T_k``'s translation times ``s``, whose error
   is exactly ``xi`` in gtsam's ``(phi, rho)`` order), the edge's covariance as its noise model;
   the first tuple's scale held (the global scale gauge) and the first node held (the SE(3)
   gauge), both by tight priors. The start: ``rounds`` fast solves of the same graph at fixed
   scales (gtsam's C++ ``BetweenFactorPose3``), the scales in closed form (:func:`tuple_scales`)
   against the translation-recovery poses and then between the solves; then at most
   ``joint_iterations`` Gauss-Newton iterations of the joint graph (:func:`_gauss_newton`: the lowest
   error seen, which Levenberg-Marquardt's damping reached only slowly along a long stream's scale
   drift; its Python factor costs about 0.1 ms per edge and iteration). ``robust="gnc"`` runs the first fast solve under
   ``gtsam.GncLMOptimizer`` (truncated least squares, inlier threshold ``gnc_chi2`` on the 6-dof
   whitened error; gtsam's GNC clones its factors, which a Python factor cannot do; with
   ``gnc_thresholds``, one threshold per edge, :func:`geocond_core.control.gnc.gnc_tls` instead), and the
   later solves keep its outliers (weight < 0.5) at 1e-6 of their weight. The edges of one tuple are not
   independent: its ``E`` pairs among ``n`` frames derive from the backbone's ``n`` poses, so the
   joint solve multiplies their covariances by ``E / (n - 1)`` (:func:`tuple_inflation`; 2.5 for all
   pairs of 5 frames) and counts the tuple's information once; the fast start and GNC's inlier test
   use the published (marginal) covariances. Without it the pose covariances of step 6 are too small
   by that factor (``tests/core/control/test_fusion.py``'s Monte Carlo of per-frame backbone noise).
6. **Pose covariances** (``covariance_of``, full mode): ``gtsam.Marginals`` of the joint graph at
   its solution; gtsam's body-frame tangent ``(phi, rho)`` rotated into world axes and put in ROS
   order, ``(x, y, z, rx, ry, rz)`` about the fused world frame's fixed axes
   (``geometry_msgs/PoseWithCovariance``), in the solve's gauge: relative to the first node (held)
   and in the first tuple's scale, the tuple scales' uncertainty marginalised. Where a piece of the
   stream shares too little with the rest to fix its scale (two pieces joined at one frame: the
   relative scale is unobservable, the joint graph's information singular and gtsam's ``Marginals``
   indeterminate), the marginals are taken with a weak prior on every tuple's log-scale at its
   solution (std 10, or 1 where the edges are so tight that gtsam cannot factor the graph with a
   prior that weak: :data:`~geocond_core.control.fusion_marginals.FREE_SCALE_PRIOR_STDS`): the frames
   of such a piece get a covariance that says their distance from the gauge is unknown, instead of none
   (``FusionResult.scale_prior``); the estimate itself is unchanged. The global test
   (:func:`~geocond_core.control.fusion_marginals.variance_factor`): where the inlier edges' residuals at
   the solution exceed what their covariances allow (chi2 over the redundancy, ``global_test`` level),
   the marginals are scaled by the a-posteriori variance factor (``FusionResult.covariance_scale``).

The evaluation metric :func:`geocond_core.geometry.alignment.ate_sim3` aligns the estimated camera centres to ground truth with the
Umeyama similarity (scale, rotation, translation; as ``evo_ape --align --correct_scale``) and
returns the RMSE of the aligned centres.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from geocond_core.control.covariance import to_gtsam_order
from geocond_core.control.fusion_marginals import GLOBAL_TEST_LEVEL, pose_covariances, variance_factor
from geocond_core.control.scaled_between import scaled_between_factor
from geocond_core.geometry import camera_centers

__all__ = ["FusionResult", "fuse", "world_directions", "mfas_inliers", "linear_centres",
           "recover_centres", "tuple_scales", "tuple_inflation", "fixed_sigma_covariance", "inlier_count_covariance",
           "GNC_CHI2"]

#: GNC's TLS inlier threshold on a Pose3 factor's cost (gtsam's ``0.5 ||r||^2``): chi2(6) at 0.99
GNC_CHI2 = 16.81


@dataclass(frozen=True, eq=False)
class FusionResult:
    """``node_ids (N,)``; ``cam_from_world (N,4,4)`` (NaN for nodes outside the fused component);
    ``fused (N,)`` bool; per edge ``used``/``direction_inlier (P,)`` bool, ``gnc_weight (P,)``;
    ``scales``: tuple id -> scale; ``centres_sfm (N,3)``: the translation-recovery centres;
    ``pose_covariance``: node id -> ROS-order 6x6 world-axes covariance of its world-from-camera pose
    (the nodes :func:`fuse` was asked for, full mode; see the module docstring, step 6);
    ``tuple_inflation``: tuple id -> the factor its edges' covariances got in the joint solve (step 5;
    empty with ``tuple_correlation=False`` or without a Pose3 graph); ``scale_prior``: the std of the
    weak log-scale priors the pose covariances needed (step 6: a piece's scale is unobservable), 0 if none;
    ``variance_factor`` / ``redundancy``: the joint solve's a-posteriori variance factor and its redundancy
    (NaN / 0 without a Pose3 graph or redundancy), ``covariance_scale``: the factor the pose covariances got
    (step 6's global test; 1 where it passed)."""

    node_ids: np.ndarray
    cam_from_world: np.ndarray
    fused: np.ndarray
    used: np.ndarray
    direction_inlier: np.ndarray
    gnc_weight: np.ndarray
    scales: dict[int, float]
    centres_sfm: np.ndarray
    mode: str
    pose_covariance: dict[int, np.ndarray] = field(default_factory=dict)  # node id -> (6, 6), step 6
    tuple_inflation: dict[int, float] = field(default_factory=dict)  # tuple id -> covariance factor, step 5
    scale_prior: float = 0.0  # step 6: std of the weak priors on the tuple log-scales the marginals took (0: none)
    variance_factor: float = float("nan")  # step 6: sigma0^2 = chi2 / r of the joint solve's inlier edges
    redundancy: float = 0.0
    covariance_scale: float = 1.0  # step 6: sigma0^2 where the global test rejected the edges' covariances, else 1

    @property
    def centres(self) -> np.ndarray:
        """Camera centres ``(N, 3)`` in the fused world frame."""
        return camera_centers(self.cam_from_world)


def _check(frame_ids: Any, T: Any, tuple_id: Any, weights: Any, covariance: Any) -> tuple:
    f = np.asarray(frame_ids)
    T = np.asarray(T, np.float64)
    if f.ndim != 2 or f.shape[1] != 2:
        raise ValueError(f"frame_ids: expected (P, 2), got {f.shape}")
    P = len(f)
    if T.shape != (P, 4, 4) or not np.isfinite(T).all():
        raise ValueError(f"T: expected finite ({P}, 4, 4) relative poses, got {T.shape}")
    tid = np.asarray(tuple_id, np.int64).reshape(-1)
    w = np.ones(P) if weights is None else np.asarray(weights, np.float64).reshape(-1)
    if len(tid) != P or len(w) != P:
        raise ValueError(f"tuple_id and weights: expected length {P}, got {len(tid)}, {len(w)}")
    if not (np.isfinite(w).all() and (w >= 0).all()):
        raise ValueError("weights: must be finite and >= 0")
    cov = None
    if covariance is not None:
        cov = np.asarray(covariance, np.float64).reshape(P, 6, 6)
        if not np.isfinite(cov).all():
            raise ValueError("covariance: non-finite values")
    if (f[:, 0] == f[:, 1]).any():
        raise ValueError("frame_ids: an edge joins a frame to itself")
    return f.astype(np.int64), T, tid, w, cov


def world_directions(T: np.ndarray, R_wj: np.ndarray) -> np.ndarray:
    """Unit world directions ``(P, 3)`` of ``c_i - c_j`` from ``T (P,4,4)`` and ``R_wj (P,3,3)``."""
    d = np.einsum("pab,pb->pa", R_wj, T[:, :3, 3])
    n = np.linalg.norm(d, axis=1, keepdims=True)
    return d / np.where(n > 0, n, 1.0)


def mfas_inliers(keys: np.ndarray, directions: np.ndarray, n_projections: int = 48, threshold: float = 0.1,
                 seed: int = 0) -> np.ndarray:
    """1DSfM / MFAS inlier mask ``(P,)`` of world directions ``directions (P,3)`` of ``c_b - c_a``, ``keys (P,2) = (a, b)``."""
    import gtsam

    noise = gtsam.noiseModel.Isotropic.Sigma(2, 0.01)
    meas = [gtsam.BinaryMeasurementUnit3(int(a), int(b), gtsam.Unit3(d), noise) for (a, b), d in zip(keys, directions)]
    if len(meas) < 3:
        return np.ones(len(meas), bool)
    rng = np.random.default_rng(seed)
    picks = rng.choice(len(meas), size=min(n_projections, len(meas)), replace=False)
    total: dict[tuple[int, int], float] = {}
    for p in picks:
        w = gtsam.MFAS(meas, gtsam.Unit3(directions[p])).computeOutlierWeights()
        for kp, v in w.items():
            total[tuple(kp)] = total.get(tuple(kp), 0.0) + v / len(picks)
    return np.array([total.get((int(a), int(b)), 0.0) < threshold for a, b in keys])


def linear_centres(keys: np.ndarray, directions: np.ndarray, sigmas: np.ndarray, n_nodes: int) -> np.ndarray:
    """Camera centres ``(n_nodes, 3)`` (NaN for nodes without a measurement) from world directions
    ``directions (P, 3)`` of ``c_b - c_a``, ``keys (P, 2) = (a, b)``, by the linear cross-product method
    (Govindu, CVPR 2001): minimise ``sum |[d]_x (c_b - c_a)|^2 / sigma^2`` with the first measured node
    at the origin and unit norm (the smallest eigenvector of the sparse normal matrix; dense below 200
    nodes), the sign with ``sum d . (c_b - c_a) > 0``. Deterministic; the initial values of
    :func:`recover_centres`."""
    import scipy.sparse as sp

    keys = np.asarray(keys, np.int64)
    d = np.asarray(directions, np.float64)
    present = np.unique(keys)
    out = np.full((n_nodes, 3), np.nan)
    n = len(present)
    if n < 2:
        return out
    index = -np.ones(max(int(n_nodes), int(present[-1]) + 1), np.int64)
    index[present] = np.arange(n)
    w = 1.0 / np.maximum(np.asarray(sigmas, np.float64), 1e-9)
    X = np.zeros((len(d), 3, 3))
    X[:, 0, 1], X[:, 0, 2], X[:, 1, 2] = -d[:, 2], d[:, 1], -d[:, 0]
    X -= np.swapaxes(X, 1, 2)
    X *= w[:, None, None]
    rows = np.broadcast_to((3 * np.arange(len(d))[:, None] + np.arange(3))[:, :, None], (len(d), 3, 3))
    parts = []
    for node, sign in ((index[keys[:, 1]], 1.0), (index[keys[:, 0]], -1.0)):
        cols = np.broadcast_to((3 * node[:, None] + np.arange(3))[:, None, :], (len(d), 3, 3))
        parts.append((rows.ravel(), cols.ravel(), (sign * X).ravel()))
    r, c, v = (np.concatenate(z) for z in zip(*parts))
    A = sp.csc_matrix((v, (r, c)), shape=(3 * len(d), 3 * n))[:, 3:]  # node 0 at the origin: the gauge
    M = (A.T @ A).tocsc()
    if M.shape[0] <= 600:
        x = np.linalg.eigh(M.toarray())[1][:, 0]
    else:
        from scipy.sparse.linalg import eigsh

        shift = -1e-9 * max(float(M.diagonal().mean()), 1e-300)  # M - shift I is positive definite
        x = eigsh(M, k=1, sigma=shift, which="LM")[1][:, 0]
    cen = np.vstack([np.zeros(3), x.reshape(n - 1, 3)])
    if np.sum(np.einsum("pa,pa->p", d, cen[index[keys[:, 1]]] - cen[index[keys[:, 0]]])) < 0:
        cen = -cen
    out[present] = cen
    return out


def recover_centres(keys: np.ndarray, directions: np.ndarray, sigmas: np.ndarray, n_nodes: int,
                    seed: int = 0) -> np.ndarray:
    """Camera centres ``(n_nodes, 3)`` from world directions of ``c_b - c_a`` (``gtsam.TranslationRecovery``).

    Started from :func:`linear_centres` scaled to the gauge gtsam fixes (the first measurement's length
    1), or, where that solution is degenerate (its mass on fewer than a quarter of the nodes: a node
    free to slide, e.g. along collinear directions), from positions drawn uniformly in the unit cube
    with ``seed``. Never from gtsam's own random start, which draws from a generator it keeps across
    calls, so results would depend on what ran before."""
    import gtsam

    keys = np.asarray(keys, np.int64)
    meas = [gtsam.BinaryMeasurementUnit3(int(a), int(b), gtsam.Unit3(d), gtsam.noiseModel.Isotropic.Sigma(2, float(s)))
            for (a, b), d, s in zip(keys, directions, sigmas)]
    present = np.unique(keys)
    c0 = linear_centres(keys, directions, sigmas, n_nodes)
    a, b = keys[0]
    length = float(np.linalg.norm(c0[b] - c0[a]))
    r2 = np.sum((c0[present] - c0[present].mean(0)) ** 2, axis=1)
    spread = float(r2.sum() ** 2 / max(np.sum(r2**2), 1e-300))  # participation ratio: nodes carrying the mass
    if not (np.isfinite(length) and length > 1e-9 and spread >= len(present) / 4):
        c0 = np.full((n_nodes, 3), np.nan)
        c0[present] = np.random.default_rng(seed).uniform(-1.0, 1.0, (len(present), 3))
        length = max(float(np.linalg.norm(c0[b] - c0[a])), 1e-9)
    c0 = (c0 - c0[a]) / length
    init = gtsam.Values()
    for k in present:
        init.insert(int(k), gtsam.Point3(*c0[k]))
    vals = gtsam.TranslationRecovery().run(meas, 1.0, [], init)
    out = np.full((n_nodes, 3), np.nan)
    for k in range(n_nodes):
        if vals.exists(k):
            out[k] = vals.atPoint3(k)
    return out


def tuple_scales(keys: np.ndarray, T: np.ndarray, tuple_id: np.ndarray, T_cw: np.ndarray,
                 inv_var: np.ndarray | None = None) -> dict[int, float]:
    """Per tuple, the scale ``s`` minimising ``sum w |s t_k - t(T_j T_i^-1)|^2`` over its edges (keys ``(j, i)``
    rows of ``T_cw``, the current camera-from-world poses)."""
    j, i = keys[:, 0], keys[:, 1]
    rel_t = T_cw[j, :3, 3] - np.einsum("pab,pb->pa", T_cw[j, :3, :3] @ np.swapaxes(T_cw[i, :3, :3], 1, 2),
                                       T_cw[i, :3, 3])
    t = T[:, :3, 3]
    w = np.ones(len(t)) if inv_var is None else inv_var
    out = {}
    for k in np.unique(tuple_id):
        m = tuple_id == k
        den = float(np.sum(w[m] * np.sum(t[m] * t[m], 1)))
        num = float(np.sum(w[m] * np.sum(t[m] * rel_t[m], 1)))
        out[int(k)] = num / den if den > 0 and num > 0 else float("nan")
    return out


def fixed_sigma_covariance(P: int, sigma: float = 0.05) -> np.ndarray:
    """One isotropic ``sigma`` (rad and tuple units) for every edge ``(P, 6, 6)`` (as VGGT-SLAM's 0.05)."""
    return np.broadcast_to(np.eye(6) * sigma**2, (P, 6, 6)).copy()


def inlier_count_covariance(num_inliers: np.ndarray, sigma_at_100: float = 0.05) -> np.ndarray:
    """Isotropic ``sigma = sigma_at_100 sqrt(100 / n_inliers)`` per edge ``(P, 6, 6)`` (n clipped to >= 1)."""
    n = np.maximum(np.asarray(num_inliers, np.float64), 1.0)
    s2 = sigma_at_100**2 * 100.0 / n
    return np.eye(6)[None] * s2[:, None, None]


def _scaled(T: np.ndarray, s: float) -> np.ndarray:
    """``T (4, 4)`` with its translation times ``s``."""
    out = np.array(T, np.float64)
    out[:3, 3] *= s
    return out


def _scaled_cov(C: np.ndarray, s: float) -> np.ndarray:
    """A gtsam-order 6x6 covariance of a pose whose translation is multiplied by ``s``."""
    D = np.diag([1.0, 1.0, 1.0, s, s, s])
    return D @ C @ D


def _pose3(T_wc: np.ndarray) -> Any:
    import gtsam

    return gtsam.Pose3(gtsam.Rot3(T_wc[:3, :3]), gtsam.Point3(*T_wc[:3, 3]))


def fuse(frame_ids: Any, T: Any, tuple_id: Any, weights: Any = None, covariance: Any = None, *,
         mode: Literal["sfm", "full"] = "full", robust: Literal["none", "gnc"] = "none", rounds: int = 3,
         joint_iterations: int = 10,
         joint_solver: Literal["gauss_newton", "lm"] = "gauss_newton",
         n_projections: int = 48, mfas_threshold: float = 0.1, gnc_chi2: float = GNC_CHI2, seed: int = 0,
         rotation_solver: str | None = None, max_iterations: int = 100, covariance_of: Any = None,
         tuple_correlation: bool = True, global_test: float | None = GLOBAL_TEST_LEVEL,
         gnc_thresholds: Any = None) -> FusionResult:
    """Fuse edges into camera poses (see the module docstring).

    ``mode="sfm"`` stops after translation recovery (rotations + centres); ``"full"`` adds the Pose3
    refinement with ``covariance`` (``None``: identity covariance). ``gnc_chi2``: TLS inlier threshold
    on a factor's cost ``0.5 ||r||^2`` (gtsam's; default :data:`GNC_CHI2`); ``gnc_thresholds (P,)``: one per
    edge instead (e.g. :func:`geocond_core.control.gnc.inlier_thresholds` of the edges' failure
    probabilities), solved by :func:`geocond_core.control.gnc.gnc_tls`. ``rotation_solver``: that of
    :func:`~geocond_core.control.posegraph.average_rotations`; ``None``: ``"gnc_tls"`` with
    ``robust="gnc"``, else ``"chordal_lm"``. ``rounds`` / ``joint_iterations``: the fast start's solves and
    the joint solve's iteration cap (module docstring, step 5); ``joint_solver``: its optimiser
    (``"lm"``: Levenberg-Marquardt, the route before Gauss-Newton, for comparison). ``covariance_of``: node ids whose pose covariance to
    return (``mode="full"``; ids not fused are left out, and those whose marginal gtsam finds
    indeterminate: all of them when the whole linear system is). ``tuple_correlation``: the joint solve counts each tuple's information
    once (:func:`tuple_inflation`); ``False`` treats every edge as an independent measurement.
    ``global_test``: level of step 6's global test (``None``: the pose covariances are never scaled).
    """
    import gtsam

    from geocond_core.control.posegraph import average_rotations

    f, T, tid, w, cov = _check(frame_ids, T, tuple_id, weights, covariance)
    gnc_thr = None if gnc_thresholds is None else np.asarray(gnc_thresholds, np.float64)
    if gnc_thr is not None and (gnc_thr.shape != (len(f),) or not (gnc_thr > 0).all()):
        raise ValueError(f"gnc_thresholds: expected ({len(f)},) positive values, got shape {gnc_thr.shape}")
    if mode not in ("sfm", "full") or robust not in ("none", "gnc") or joint_solver not in ("gauss_newton", "lm"):
        raise ValueError(f"mode must be sfm or full, robust none or gnc and joint_solver gauss_newton or lm, got "
                         f"{mode!r}, {robust!r}, {joint_solver!r}")
    if cov is None:
        cov = np.broadcast_to(np.eye(6), (len(f), 6, 6)).copy()
    if rotation_solver is None:
        rotation_solver = "gnc_tls" if robust == "gnc" else "chordal_lm"
    ra = average_rotations(f, T[:, :3, :3], w, solver=rotation_solver)
    node_ids = ra.node_ids
    N = len(node_ids)
    index = {int(n): k for k, n in enumerate(node_ids)}
    ki = np.array([index[int(a)] for a in f[:, 0]], np.int64)
    kj = np.array([index[int(b)] for b in f[:, 1]], np.int64)
    main = int(np.argmax(ra.component_sizes))
    in_main = ra.labels == main
    used = ra.used & in_main[ki] & in_main[kj] & (np.linalg.norm(T[:, :3, 3], axis=1) > 0)
    comp = np.flatnonzero(in_main)
    local = -np.ones(N, np.int64)
    local[comp] = np.arange(len(comp))
    R_wc = ra.rotations
    # directions of c_i - c_j in the world frame: measurement (a, b) = (j, i)
    d = world_directions(T, R_wc[kj])
    keys = np.column_stack([local[kj], local[ki]])
    # the translation block split into the direction (tangent) part and the length part along
    # t, both in camera-i axes (rho = R^T dt): direction sigma [rad] = tangent std / |t|
    tn2 = np.maximum(np.sum(T[:, :3, 3] ** 2, axis=1), 1e-300)
    d_i = np.einsum("pba,pb->pa", T[:, :3, :3], T[:, :3, 3]) / np.sqrt(tn2)[:, None]
    along = np.einsum("pa,pab,pb->p", d_i, cov[:, :3, :3], d_i)
    tangent = (np.trace(cov[:, :3, :3], axis1=1, axis2=2) - along) / 2.0
    sig_dir = np.minimum(np.sqrt(np.maximum(tangent / tn2, 1e-12)), 1.0)
    inl = np.zeros(len(f), bool)
    idx = np.flatnonzero(used)
    inl[idx] = mfas_inliers(keys[idx], d[idx], n_projections, mfas_threshold, seed)
    idx = np.flatnonzero(used & inl)
    if len(idx) == 0:
        raise ValueError("no translation direction survived: the graph has no usable edge")
    c = recover_centres(keys[idx], d[idx], sig_dir[idx], len(comp))
    T_wc = np.full((N, 4, 4), np.nan)
    T_wc[comp] = np.eye(4)
    T_wc[comp, :3, :3] = R_wc[comp]
    T_wc[comp, :3, 3] = c
    centres_sfm = np.full((N, 3), np.nan)
    centres_sfm[comp] = c
    fused = in_main & np.isfinite(c).all(1)[np.clip(local, 0, None)]
    gnc_w = np.where(used & inl, 1.0, 0.0)
    scales: dict[int, float] = {}

    def cw(Twc: np.ndarray) -> np.ndarray:
        out = np.tile(np.eye(4), (len(Twc), 1, 1))
        R = np.swapaxes(Twc[:, :3, :3], 1, 2)
        out[:, :3, :3] = R
        out[:, :3, 3] = -np.einsum("pab,pb->pa", R, Twc[:, :3, 3])
        return out

    if mode == "full":
        kk = np.column_stack([kj, ki])[idx]
        inv_var = 1.0 / np.maximum(along[idx], 1e-300)
        # start: each tuple's scale in closed form against the translation-recovery poses
        scales = tuple_scales(kk, T[idx], tid[idx], cw(np.nan_to_num(T_wc)), inv_var)
        tuples = sorted(k for k, v in scales.items() if np.isfinite(v))
        scale_key = {k: len(comp) + n for n, k in enumerate(tuples)}  # pose keys are 0 .. len(comp) - 1
        G = to_gtsam_order(cov[idx])
        factor_edges = [m for m, e in enumerate(idx) if int(tid[e]) in scale_key]
    graph = vals = None
    inflation: dict[int, float] = {}
    fit = (float("nan"), 0.0, 1.0)
    if mode == "full" and factor_edges:  # (without a tuple of usable scale the translation-recovery poses stand)
        anchor = int(tid[idx[factor_edges[0]]])  # the global scale gauge: the first usable edge's tuple
        # the nodes the factors reach (and the gauge node); any other keeps its translation-recovery pose
        held = sorted({int(comp[0])} | {int(n) for m in factor_edges for n in (kj[idx[m]], ki[idx[m]])})
        init = gtsam.Values()
        for n in held:
            init.insert(int(local[n]), _pose3(T_wc[n]))
        first = int(local[comp[0]])
        prior = gtsam.PriorFactorPose3(first, _pose3(T_wc[comp[0]]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6))
        lm = gtsam.LevenbergMarquardtParams()
        lm.setMaxIterations(max_iterations)
        inlier = np.ones(len(factor_edges), bool)
        kk_f, tid_f = kk[factor_edges], tid[idx[factor_edges]]

        def fixed_graph(inflation: np.ndarray) -> Any:
            """The graph at the current ``scales``, factor m's covariance times ``inflation[m]`` (left out
            where infinite)."""
            g = gtsam.NonlinearFactorGraph()
            g.add(prior)
            for m, k in zip(factor_edges, inflation):
                if np.isfinite(k):
                    e, s = idx[m], scales[int(tid[idx[m]])]
                    g.add(gtsam.BetweenFactorPose3(int(local[kj[e]]), int(local[ki[e]]), _pose3(_scaled(T[e], s)),
                                                   gtsam.noiseModel.Gaussian.Covariance(_scaled_cov(G[m], s) * k)))
            return g

        for r in range(max(int(rounds), 1)):
            # fast start (gtsam's C++ BetweenFactorPose3 at fixed scales, closed-form scale updates between
            # solves); robust: GNC-TLS in the first round picks the inliers (gtsam's GNC clones its factors,
            # which a Python CustomFactor cannot do)
            fixed = fixed_graph(np.where(inlier, 1.0, _OUTLIER_INFLATION))
            if robust == "gnc" and r == 0 and gnc_thr is not None:
                from geocond_core.control.gnc import gnc_tls

                robust_factors = [fixed.at(k) for k in range(1, fixed.size())]
                init, w_gnc = gnc_tls(lambda wk: fixed_graph(np.where(wk > 0, 1.0 / np.maximum(wk, 1e-300), np.inf)),
                                      lambda v: np.array([fc.error(v) for fc in robust_factors]), init,
                                      gnc_thr[idx[factor_edges]],
                                      solve=lambda g, v: gtsam.LevenbergMarquardtOptimizer(g, v, lm).optimize())
                gnc_w[:] = 0.0
                gnc_w[idx[factor_edges]] = w_gnc
                inlier = w_gnc >= 0.5
            elif robust == "gnc" and r == 0:
                gp = gtsam.GncLMParams(lm)
                gp.setLossType(gtsam.GncLossType.TLS)
                gp.setKnownInliers([0])
                opt = gtsam.GncLMOptimizer(fixed, init, gp)
                opt.setInlierCostThresholds(float(gnc_chi2))
                init = opt.optimize()
                w_gnc = np.asarray(opt.getWeights())[1:1 + len(factor_edges)]
                gnc_w[:] = 0.0
                gnc_w[idx[factor_edges]] = w_gnc
                inlier = w_gnc >= 0.5
            else:
                init = gtsam.LevenbergMarquardtOptimizer(fixed, init, lm).optimize()
            if r + 1 < rounds:
                T_now = np.nan_to_num(T_wc.copy())
                for n in held:
                    T_now[n] = init.atPose3(int(local[n])).matrix()
                w_s = np.where(inlier, inv_var[factor_edges], 0.0)
                new = tuple_scales(kk_f, T[idx[factor_edges]], tid_f, cw(T_now), w_s)
                scales = {k: (scales[k] if k == anchor or not np.isfinite(new.get(k, np.nan)) else new[k])
                          for k in tuples}
        # the joint solve: poses and log-scales together (scaled_between), from the fast start
        for k in tuples:
            init.insert(scale_key[k], float(np.log(scales[k])))
        graph = gtsam.NonlinearFactorGraph()
        graph.add(prior)
        graph.add(gtsam.PriorFactorDouble(scale_key[anchor], float(np.log(scales[anchor])),
                                          gtsam.noiseModel.Isotropic.Sigma(1, 1e-6)))
        ok_e = idx[np.asarray(factor_edges, np.int64)[inlier]]  # the inlier edges: inflation and the global test
        if tuple_correlation:
            inflation = tuple_inflation(f[ok_e], tid[ok_e])
        for m, ok in zip(factor_edges, inlier):  # GNC's outliers stay, at 1e-6 of their weight
            e = idx[m]
            key_s = scale_key[int(tid[e])]
            c = inflation.get(int(tid[e]), 1.0) if ok else _OUTLIER_INFLATION
            graph.add(scaled_between_factor(int(local[kj[e]]), int(local[ki[e]]), key_s, T[e], G[m] * c))
        if joint_solver == "gauss_newton":
            vals = _gauss_newton(graph, init, joint_iterations)
        else:
            vals = _levenberg_marquardt(graph, init, joint_iterations)
        for n in held:
            T_wc[n] = vals.atPose3(int(local[n])).matrix()
        scales = {k: float(np.exp(vals.atDouble(scale_key[k]))) for k in tuples}
        fit = variance_factor(2.0 * sum(float(graph.at(2 + m).error(vals)) for m in np.flatnonzero(inlier)),
                              np.column_stack([kj, ki])[ok_e], tid[ok_e], inflation, (int(comp[0]), anchor),
                              global_test)
    pose_cov: dict[int, np.ndarray] = {}
    scale_prior = 0.0
    if graph is not None and covariance_of is not None:
        want = [int(n) for n in np.atleast_1d(np.asarray(covariance_of, np.int64)) if int(n) in index]
        want = [n for n in want if fused[index[n]] and vals.exists(int(local[index[n]]))]
        if want:
            pose_cov, scale_prior = pose_covariances(graph, vals, {n: int(local[index[n]]) for n in want},
                                                     {n: T_wc[index[n], :3, :3] for n in want},
                                                     [scale_key[k] for k in tuples if k != anchor])
            pose_cov = {n: C * fit[2] for n, C in pose_cov.items()}
    T_cw = np.full((N, 4, 4), np.nan)
    T_cw[fused] = cw(T_wc[fused])
    return FusionResult(node_ids=node_ids, cam_from_world=T_cw, fused=fused, used=used, direction_inlier=inl,
                        gnc_weight=gnc_w, scales=scales, centres_sfm=centres_sfm, mode=mode, pose_covariance=pose_cov,
                        tuple_inflation=inflation, scale_prior=scale_prior, variance_factor=fit[0],
                        redundancy=fit[1], covariance_scale=fit[2])


def tuple_inflation(frame_ids: np.ndarray, tuple_id: np.ndarray) -> dict[int, float]:
    """Covariance factor per tuple for edges that derive from their tuple's poses (step 5 of the module docstring).

    A tuple's ``E`` edges among ``n`` frames are functions of ``n`` poses, not ``E`` independent
    measurements: added as independent factors they count its information ``E / (n - 1)`` times.
    Exact for one pose-noise draw per frame in the linear case (the complete graph ``K_n``: effective
    resistance ``2 / n`` against the true ``1`` of a difference of two poses, ``E / (n - 1) = n / 2``);
    1 for a spanning tree. ``frame_ids (P, 2)``, ``tuple_id (P,)``; returns tuple id -> ``E / max(n - 1, 1)``.
    """
    f = np.asarray(frame_ids, np.int64).reshape(-1, 2)
    t = np.asarray(tuple_id, np.int64).reshape(-1)
    out = {}
    for k in np.unique(t):
        fk = f[t == k]
        out[int(k)] = len(fk) / max(len(np.unique(fk)) - 1, 1)
    return out


def _gauss_newton(graph: Any, init: Any, iterations: int, rtol: float = 1e-6) -> Any:
    """At most ``iterations`` Gauss-Newton steps of ``graph`` from ``init``; the values of lowest error seen.

    The joint graph's soft direction (scale drift along a chain of tuples) is what Levenberg-Marquardt's
    damping slows down: a long stream's joint solve gained little per LM iteration, while undamped steps
    reach its minimum in three or four (a first step may overshoot, the next ones land; ``bench_fusion.py``).
    Stops when the error changes by less than ``rtol`` (relative); falls back to Levenberg-Marquardt from
    ``init`` when no step lowers the error or gtsam finds the linear system indeterminate at the start.
    """
    import gtsam

    best, best_err = init, float(graph.error(init))
    prev = best_err
    opt = gtsam.GaussNewtonOptimizer(graph, init, gtsam.GaussNewtonParams())
    for _ in range(max(int(iterations), 0)):
        try:
            opt.iterate()
        except RuntimeError:  # IndeterminantLinearSystemException: a node or scale the edges barely hold
            break
        err = float(opt.error())
        if not np.isfinite(err):
            break
        if err < best_err:  # a copy: values() is a reference into the optimizer's state, which the
            best, best_err = gtsam.Values(opt.values()), err  # next iterate() frees (read later: a segfault)
        if abs(prev - err) <= rtol * max(prev, 1e-12):
            break
        prev = err
    if best is init and iterations > 0:
        best = _levenberg_marquardt(graph, init, iterations)
    return best


def _levenberg_marquardt(graph: Any, init: Any, iterations: int) -> Any:
    """At most ``iterations`` Levenberg-Marquardt iterations of ``graph`` from ``init`` (gtsam's defaults else)."""
    import gtsam

    lm = gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(int(iterations))
    return gtsam.LevenbergMarquardtOptimizer(graph, init, lm).optimize()


#: covariance factor of the edges GNC rejected, kept in the joint solve so that nothing it holds floats
_OUTLIER_INFLATION = 1e6


# --------------------------------------------------------------------------- rendered-stream experiment


