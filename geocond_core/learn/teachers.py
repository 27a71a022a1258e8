"""Reliability teachers (paper Sec. 3.4): orbit variance, ground-truth error, cycle residuals.

Conventions (binding): extrinsics camera-from-world ``(*, S, 4, 4)``; relative pose of a pair
``T_ij = T_j inv(T_i)`` (camera i -> camera j), ``R_ij = R_j R_i^T``; angles in degrees.

* **Orbit variance** ``u_perm_ij`` (paper Eq. 6): the backbone is run on K permutations
  ``pi_k`` of the tuple; each run's relative translations ``t^(k)_ij`` are mapped back to the
  original frame indices and ``u_ij = 2 / (K (K - 1)) sum_{a<b} d_t(t^(a)_ij, t^(b)_ij)``.
  A pair whose translation is undefined in a run (a frame lost, or a zero translation) counts
  ``undefined_deg`` (default 180, the maximum of ``d_t``) against every other run.
* **Ground-truth error** ``e_ij = max(d_R, d_t)`` against ground-truth poses. Pairs with a lost
  frame get ``lost_error_deg`` (default 180: a failure at any threshold). Where the
  ground-truth translation vanishes (``|t_ij| <= gt_translation_eps``, pure rotation) its
  direction is undefined: ``d_t`` is NaN and ``e = d_R``.
* **Cycle residual** of an edge (i, j): the mean over the triangles (i, j, k) whose other two
  edges were estimated of ``angle(R_ki R_jk R_ij)``. With our ``T_ij`` convention this is the
  loop i -> j -> k -> i, which closes to the identity; it equals the paper's
  ``angle(R_ij R_jk R_ki)`` written in the opposite (``R_ij`` maps j to i) convention. Edges
  without any triangle get NaN (and ``counts == 0`` with ``return_counts``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from geocond_core.learn.features import all_pairs
from geocond_core.geometry import relative_poses, rotation_angle_deg, rotation_error_deg, translation_angle_deg
from geocond_core.backbones.base import Backbone, FeatureCachingBackbone
from geocond_core.prediction import Prediction

__all__ = [
    "OrbitVariance",
    "PairwiseEdges",
    "orbit_variance",
    "orbit_variance_from_extrinsics",
    "gt_pose_error",
    "failure_labels",
    "cycle_residuals",
    "pairwise_edges",
    "pairwise_edges_from_result",
]



# --------------------------------------------------------------------------- orbit variance
@dataclass(frozen=True, eq=False)
class OrbitVariance:
    """Output of :func:`orbit_variance`.

    Attributes:
        u: ``(S, S)`` orbit variance in degrees, symmetric, zero diagonal, original indexing.
        permutations: ``(K, S)`` int64; run k saw original frame ``permutations[k, a]`` at
            position ``a`` (row 0 is the identity when ``include_identity``).
        extrinsics: ``(K, S, 4, 4)`` each run's extrinsics mapped back to original indexing.
        lost: ``(K, S)`` lost flags in original indexing.
        predictions: the K raw predictions (in permuted order).
        results: the K :class:`~geocond_core.backbones.classical.ClassicalResult` when the
            backbone is a ``FeatureCachingBackbone`` (``None`` otherwise), e.g. for bundle adjustment
            of the identity run.
    """

    u: np.ndarray
    permutations: np.ndarray
    extrinsics: np.ndarray
    lost: np.ndarray
    predictions: tuple[Prediction, ...]
    results: tuple[Any, ...] | None = None


def orbit_variance_from_extrinsics(
    extrinsics: np.ndarray, lost: np.ndarray | None = None, *, undefined_deg: float = 180.0
) -> np.ndarray:
    """Orbit variance ``(S, S)`` from K runs' extrinsics already in the original indexing.

    Args:
        extrinsics: ``(K, S, 4, 4)`` camera-from-world poses of K runs (K >= 2).
        lost: optional ``(K, S)`` bool lost flags.
        undefined_deg: ``d_t`` charged when either translation of a pair is undefined.
    """
    E = np.asarray(extrinsics, dtype=np.float64)
    if E.ndim != 4 or E.shape[-2:] != (4, 4) or E.shape[0] < 2:
        raise ValueError(f"extrinsics: expected shape (K >= 2, S, 4, 4), got {E.shape}")
    K, S = E.shape[:2]
    L = np.zeros((K, S), bool) if lost is None else np.asarray(lost, dtype=bool)
    if L.shape != (K, S):
        raise ValueError(f"lost: expected shape ({K}, {S}), got {L.shape}")
    pairs = all_pairs(S)
    t = relative_poses(E, pairs)[..., :3, 3]  # (K, P, 3)
    undefined = L[:, pairs].any(-1) | (np.linalg.norm(t, axis=-1) <= 0.0)  # (K, P)
    a, b = np.triu_indices(K, k=1)
    d = translation_angle_deg(t[a], t[b])  # (K(K-1)/2, P)
    d = np.where(undefined[a] | undefined[b] | ~np.isfinite(d), undefined_deg, d)
    u_p = d.mean(axis=0)
    u = np.zeros((S, S))
    u[pairs[:, 0], pairs[:, 1]] = u_p
    u[pairs[:, 1], pairs[:, 0]] = u_p
    return u


def _draw_permutations(S: int, K: int, seed: int, include_identity: bool) -> np.ndarray:
    rng = np.random.default_rng(seed)
    perms: list[tuple[int, ...]] = [tuple(range(S))] if include_identity else []
    n_max = int(np.prod(np.arange(1, S + 1, dtype=np.float64))) if S <= 12 else 10**9
    tries = 0
    while len(perms) < K:
        p = tuple(int(x) for x in rng.permutation(S))
        tries += 1
        if p not in perms or len(perms) >= n_max or tries > 1000:
            perms.append(p)
    return np.array(perms, dtype=np.int64)


def orbit_variance(
    backbone: Backbone,
    images: Sequence[np.ndarray],
    intrinsics: np.ndarray,
    frame_ids: Sequence[int] | np.ndarray | None = None,
    num_permutations: int = 6,
    seed: int = 0,
    *,
    include_identity: bool = True,
    undefined_deg: float = 180.0,
) -> OrbitVariance:
    """Frame-permutation orbit variance of a backbone on one tuple (paper Eq. 6).

    Args:
        backbone: callable ``(images, intrinsics (S, 3, 3), frame_ids) -> Prediction``. For a
            :class:`~geocond_core.backbones.base.FeatureCachingBackbone` (the classical ones) features and matches
            are computed once and reused by every permutation (they do not depend on order;
            robust estimation, reference choice and registration order do).
        images: S images; intrinsics: ``(S, 3, 3)`` or ``(3, 3)``; frame_ids: ``(S,)``.
        num_permutations: K >= 2 runs.
        seed: seed of the permutation draw.
        include_identity: make run 0 the original order (so it doubles as the FF pass).
        undefined_deg: see :func:`orbit_variance_from_extrinsics`.
    """
    S = len(images)
    if int(num_permutations) < 2:
        raise ValueError(f"num_permutations: expected >= 2, got {num_permutations}")
    if S < 2:
        raise ValueError(f"images: a tuple needs at least 2 frames, got {S}")
    Kmat = np.asarray(intrinsics, dtype=np.float64)
    if Kmat.shape == (3, 3):
        Kmat = np.broadcast_to(Kmat, (S, 3, 3)).copy()
    if Kmat.shape != (S, 3, 3):
        raise ValueError(f"intrinsics: expected shape ({S}, 3, 3) or (3, 3), got {Kmat.shape}")
    fids = np.arange(S, dtype=np.int64) if frame_ids is None else np.asarray(frame_ids)
    if fids.shape != (S,):
        raise ValueError(f"frame_ids: expected shape ({S},), got {fids.shape}")
    perms = _draw_permutations(S, int(num_permutations), int(seed), include_identity)

    classical = isinstance(backbone, FeatureCachingBackbone)
    feats = matches = None
    if classical:
        imgs, _, _ = backbone.validate_inputs(images, Kmat, fids)
        feats = backbone.extract(imgs)
        matches = {(i, j): backbone.match(feats[i], feats[j]) for i, j in all_pairs(S).tolist()}
    preds, results = [], []
    E = np.zeros((len(perms), S, 4, 4))
    lost = np.zeros((len(perms), S), bool)
    for k, p in enumerate(perms):
        imgs_p = [images[a] for a in p]
        if classical:
            m_p = {}
            for a in range(S):
                for b in range(a + 1, S):
                    oa, ob = int(p[a]), int(p[b])
                    m_p[(a, b)] = matches[(oa, ob)] if oa < ob else matches[(ob, oa)][:, ::-1].copy()
            res = backbone.run(imgs_p, Kmat[p], fids[p], features=[feats[a] for a in p], matches=m_p)
            results.append(res)
            pred = res.prediction
        else:
            pred = backbone(imgs_p, Kmat[p], fids[p])
        preds.append(pred)
        E[k, p] = pred.extrinsics
        lost[k, p] = pred.lost
    u = orbit_variance_from_extrinsics(E, lost, undefined_deg=undefined_deg)
    return OrbitVariance(u=u, permutations=perms, extrinsics=E, lost=lost, predictions=tuple(preds),
                         results=tuple(results) if classical else None)


# --------------------------------------------------------------------------- ground truth
def gt_pose_error(
    pred: Prediction | np.ndarray,
    gt_cam_from_world: np.ndarray,
    pairs: np.ndarray | None = None,
    *,
    lost: np.ndarray | None = None,
    lost_error_deg: float = 180.0,
    gt_translation_eps: float = 1e-9,
    return_components: bool = False,
):
    """Relative-pose error ``e_ij = max(d_R, d_t)`` (degrees) of predicted vs ground-truth poses.

    Args:
        pred: a :class:`Prediction` (its ``extrinsics`` and ``lost``) or ``(S, 4, 4)`` extrinsics.
        gt_cam_from_world: ``(S, 4, 4)`` ground-truth camera-from-world poses (any gauge/scale).
        pairs: ``(P, 2)`` index pairs (default all i < j).
        lost: ``(S,)`` lost flags when ``pred`` is an array (default none).
        lost_error_deg: error assigned to pairs with a lost frame (all three components).
        gt_translation_eps: ground-truth translations with norm <= this have no direction.
        return_components: also return ``d_R`` and ``d_t``.

    Returns:
        ``e (P,)`` or ``(e, d_R, d_t)``.
    """
    if isinstance(pred, Prediction):
        E = np.asarray(pred.extrinsics)
        L = np.asarray(pred.lost) if lost is None else np.asarray(lost, dtype=bool)
    else:
        E = np.asarray(pred, dtype=np.float64)
        L = np.zeros(E.shape[0], bool) if lost is None else np.asarray(lost, dtype=bool)
    G = np.asarray(gt_cam_from_world, dtype=np.float64)
    if E.ndim != 3 or E.shape[1:] != (4, 4):
        raise ValueError(f"pred: expected extrinsics of shape (S, 4, 4), got {E.shape}")
    if G.shape != E.shape:
        raise ValueError(f"gt_cam_from_world: expected shape {E.shape}, got {G.shape}")
    if L.shape != (E.shape[0],):
        raise ValueError(f"lost: expected shape ({E.shape[0]},), got {L.shape}")
    P = all_pairs(E.shape[0]) if pairs is None else np.asarray(pairs)
    Tp = relative_poses(E, P)
    Tg = relative_poses(G, P)
    dR = rotation_error_deg(Tp, Tg)
    dt = translation_angle_deg(Tp[..., :3, 3], Tg[..., :3, 3])
    gt_undef = np.linalg.norm(Tg[..., :3, 3], axis=-1) <= gt_translation_eps
    dt = np.where(gt_undef, np.nan, dt)
    e = np.fmax(dR, dt)
    lp = L[P].any(axis=1) if P.size else np.zeros(0, bool)
    e, dR, dt = (np.where(lp, lost_error_deg, x) for x in (e, dR, dt))
    return (e, dR, dt) if return_components else e


def failure_labels(errors: np.ndarray, tau: float = 30.0) -> np.ndarray:
    """Binary failure labels ``1[e > tau]`` (bool); NaN errors count as failures."""
    e = np.asarray(errors, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return ~(e <= float(tau))


# --------------------------------------------------------------------------- cycle residuals
def cycle_residuals(
    pairs: np.ndarray,
    rotations: np.ndarray,
    num_nodes: int,
    *,
    valid: np.ndarray | None = None,
    return_counts: bool = False,
):
    """Mean triangle-closure angle per edge from independently estimated relative rotations.

    Args:
        pairs: ``(P, 2)`` int edges ``(i, j)``, ``i != j``, each unordered pair at most once.
        rotations: ``(P, 3, 3)`` ``R_ij`` (camera i -> camera j, ``R_j R_i^T``).
        num_nodes: N, node ids lie in ``[0, N)``.
        valid: optional ``(P,)`` bool; invalid edges neither get nor contribute a residual.
        return_counts: also return the number of triangles per edge ``(P,)``.

    Returns:
        ``(P,)`` float64 degrees: mean over k of ``angle(R_ki R_jk R_ij)``, NaN without triangle.
    """
    p = np.asarray(pairs)
    R = np.asarray(rotations, dtype=np.float64)
    N = int(num_nodes)
    if p.ndim != 2 or p.shape[1] != 2 or (p.size and p.dtype.kind not in "iu"):
        raise ValueError(f"pairs: expected integer shape (P, 2), got {p.shape} {p.dtype}")
    P = p.shape[0]
    if R.shape != (P, 3, 3):
        raise ValueError(f"rotations: expected shape ({P}, 3, 3), got {R.shape}")
    if P and (p.min() < 0 or p.max() >= N):
        raise ValueError(f"pairs: node ids must lie in [0, {N}), got [{p.min()}, {p.max()}]")
    if P and (p[:, 0] == p[:, 1]).any():
        raise ValueError("pairs: self-loops (i, i) are not allowed")
    v = np.ones(P, bool) if valid is None else np.asarray(valid, dtype=bool)
    if v.shape != (P,):
        raise ValueError(f"valid: expected shape ({P},), got {v.shape}")
    key = np.sort(p, axis=1)
    if P and np.unique(key, axis=0).shape[0] != P:
        raise ValueError("pairs: an unordered pair appears more than once")
    v = v & np.isfinite(R).all(axis=(1, 2))
    Rd = np.tile(np.eye(3), (N, N, 1, 1))
    M = np.zeros((N, N), bool)
    i, j = p[v, 0], p[v, 1]
    Rd[i, j] = R[v]
    Rd[j, i] = np.swapaxes(R[v], -1, -2)
    M[i, j] = M[j, i] = True
    out = np.full(P, np.nan)
    counts = np.zeros(P, np.int64)
    if P:
        ii, jj = p[:, 0], p[:, 1]
        R_jk = Rd[jj]  # (P, N, 3, 3): R_{j k}
        R_ki = Rd[:, ii].swapaxes(0, 1)  # (P, N, 3, 3): R_{k i}
        loop = R_ki @ R_jk @ R[:, None]  # (P, N, 3, 3)
        k = np.arange(N)
        tri = M[jj] & M[:, ii].T & (k[None] != ii[:, None]) & (k[None] != jj[:, None]) & v[:, None]
        ang = rotation_angle_deg(loop)
        counts = tri.sum(axis=1)
        with np.errstate(invalid="ignore"):
            out = np.where(counts > 0, np.where(tri, ang, 0.0).sum(axis=1) / np.maximum(counts, 1), np.nan)
    return (out, counts) if return_counts else out


@dataclass(frozen=True, eq=False)
class PairwiseEdges:
    """Independent pairwise relative poses (one two-view estimate per pair).

    Attributes:
        pairs: ``(P, 2)`` int64 frame indices.
        rotations: ``(P, 3, 3)`` ``R_ij``; identity where not ``valid``.
        translations: ``(P, 3)`` unit ``t_ij`` (zeros where not ``valid``).
        valid: ``(P,)`` bool, the estimate exists.
        num_inliers: ``(P,)`` int64 (classical backbone; -1 otherwise).
        inlier_ratio: ``(P,)`` float64 (classical backbone; NaN otherwise).
    """

    pairs: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray
    valid: np.ndarray
    num_inliers: np.ndarray
    inlier_ratio: np.ndarray


def pairwise_edges(
    backbone: Backbone,
    images: Sequence[np.ndarray],
    intrinsics: np.ndarray,
    pairs: np.ndarray | None = None,
    *,
    features: Sequence[Any] | None = None,
) -> PairwiseEdges:
    """Estimate every edge independently, the input of :func:`cycle_residuals`.

    A :class:`~geocond_core.backbones.base.FeatureCachingBackbone` uses its two-view machinery
    (matching + USAC essential matrix) per pair, with features extracted once; any other
    backbone is run on each pair as a 2-frame tuple and ``T_ij = T_1 inv(T_0)`` is taken.
    """
    S = len(images)
    Kmat = np.asarray(intrinsics, dtype=np.float64)
    if Kmat.shape == (3, 3):
        Kmat = np.broadcast_to(Kmat, (S, 3, 3)).copy()
    if Kmat.shape != (S, 3, 3):
        raise ValueError(f"intrinsics: expected shape ({S}, 3, 3) or (3, 3), got {Kmat.shape}")
    P = all_pairs(S) if pairs is None else np.asarray(pairs, dtype=np.int64)
    if P.ndim != 2 or P.shape[1] != 2 or (P.size and (P.min() < 0 or P.max() >= S)):
        raise ValueError(f"pairs: expected (P, 2) indices in [0, {S}), got shape {P.shape}")
    n = P.shape[0]
    Rs = np.tile(np.eye(3), (n, 1, 1))
    ts = np.zeros((n, 3))
    ok = np.zeros(n, bool)
    n_in = -np.ones(n, np.int64)
    ratio = np.full(n, np.nan)

    if isinstance(backbone, FeatureCachingBackbone):
        imgs, _, _ = backbone.validate_inputs(images, Kmat, None)
        feats = backbone.extract(imgs) if features is None else list(features)
        for e, (i, j) in enumerate(P.tolist()):
            tv = backbone.two_view(feats[i], feats[j], Kmat[i], Kmat[j], i=i, j=j)
            ok[e], n_in[e], ratio[e] = tv.ok, tv.num_inliers, tv.inlier_ratio
            if tv.ok:
                Rs[e], ts[e] = tv.rotation, tv.translation
    else:
        for e, (i, j) in enumerate(P.tolist()):
            pred = backbone([images[i], images[j]], Kmat[[i, j]], np.array([0, 1]))
            if pred.lost.any():
                continue
            T = pred.extrinsics[1] @ np.linalg.inv(pred.extrinsics[0])
            nt = np.linalg.norm(T[:3, 3])
            Rs[e] = T[:3, :3]
            ts[e] = T[:3, 3] / nt if nt > 0 else 0.0
            ok[e] = True
    return PairwiseEdges(pairs=P, rotations=Rs, translations=ts, valid=ok, num_inliers=n_in, inlier_ratio=ratio)


def pairwise_edges_from_result(result: Any, pairs: np.ndarray | None = None) -> PairwiseEdges:
    """The independent two-view estimates a ``ClassicalResult`` already holds, as edges.

    :meth:`ClassicalBackbone.run` estimates every pair's two-view geometry independently before
    the multi-view registration, so its ``two_view`` entries are exactly what
    :func:`pairwise_edges` would compute (no extra cost). ``pairs`` default: all i < j.
    """
    S = result.prediction.S
    P = all_pairs(S) if pairs is None else np.asarray(pairs, dtype=np.int64)
    n = P.shape[0]
    Rs = np.tile(np.eye(3), (n, 1, 1))
    ts = np.zeros((n, 3))
    ok = np.zeros(n, bool)
    n_in = np.zeros(n, np.int64)
    ratio = np.zeros(n)
    for e, (i, j) in enumerate(P.tolist()):
        if i == j or not (0 <= i < S and 0 <= j < S):
            raise ValueError(f"pairs: invalid pair ({i}, {j}) for S = {S}")
        tv = result.two_view[(min(i, j), max(i, j))]
        ok[e], n_in[e], ratio[e] = tv.ok, tv.num_inliers, tv.inlier_ratio
        if tv.ok:
            R, t = tv.rotation, tv.translation
            if i > j:  # T_ji = inv(T_ij): R^T, -R^T t
                R, t = R.T, -R.T @ t
            Rs[e], ts[e] = R, t
    return PairwiseEdges(pairs=P, rotations=Rs, translations=ts, valid=ok, num_inliers=n_in, inlier_ratio=ratio)
