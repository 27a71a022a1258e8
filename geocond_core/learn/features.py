"""The seven per-pair conditioning features of GeoCond (paper Sec. 3.3), batched over pairs.

``phi_ij = [alpha, rho, b, theta, s_R, s_t, a]`` in the order of :data:`FEATURE_NAMES`:

* ``parallax`` (degrees): median triangulation angle ``angle(X - c_i, X - c_j)`` over the
  *mutually valid* sampled points ``X`` of both frames (points of i unprojected with i's depth
  that land in front of j, on j's image and on a valid pixel of j; and the same for j -> i),
  pooled over both directions; 0 when there is no such point.
* ``covisibility`` ([0, 1]): fraction of valid sampled points of i that project in front of
  j, inside j's image, onto a valid pixel of j (nearest pixel) whose depth agrees,
  ``|z_j(X) - D_j| <= depth_rtol * D_j`` (default 5 %); averaged over both directions i -> j
  and j -> i; 0 if none.
* ``baseline`` (unitless): ``||c_i - c_j|| / m`` with ``m`` the median valid sampled depth over
  the non-lost frames of the tuple, so it is invariant to a global scale of depth and
  translations. Fallback when no depth is valid: ``m`` = mean centre distance over pairs of
  non-lost frames (0 if that is 0).
* ``rel_rotation`` (degrees): ``d_R(R_ij, I)``, the relative rotation angle (last iteration).
* ``head_corr_rot`` (degrees): ``d_R`` between ``R_ij`` of the first and of the last camera-head
  iteration; 0 when ``L == 1``.
* ``head_corr_trans`` (degrees): translation-direction change ``d_t`` of the relative pose
  between the first and the last iteration, averaged over the two directions (``t_ij`` and
  ``t_ji``) so that it is symmetric; an undefined direction (zero translation) counts as 0;
  0 when ``L == 1``.
* ``native_conf`` ([-1, 0]): ``-(a_i + a_j) / 2``, ``a_i`` = mean normalised confidence over the
  valid sampled pixels of i (0 if none); larger = less confident.

Conventions: poses camera-from-world, ``T_ij = T_j inv(T_i)``; pixels are subsampled on the
fixed centred grid :func:`geocond_core.geometry.pixel_grid` with ``stride`` (deterministic);
projections look up the *full-resolution* depth/valid maps of the other frame at the nearest
pixel. All seven features are symmetric in (i, j), invariant to a global SE(3) change of the
world frame and to a global scale of depth and translations.

Pairs involving a lost frame get the "no evidence / worst case" values of
:data:`LOST_PAIR_FEATURES` (parallax 0, covisibility 0, baseline 0, rotation and head
corrections 180 degrees); their ``native_conf`` is computed as usual (a lost frame has
``a = 0``). Features are always finite.

Degenerate geometry (each case finite, with this meaning; ``tests/core/test_numerical_robustness.py``):

* all cameras identical (same pose): parallax 0, baseline 0, rel_rotation 0, head corrections
  0 (or their iteration-to-iteration change), co-visibility = the fraction of points whose depth
  agrees in the other frame (1 for equal depth maps) -- "no parallax at all";
* collinear centres: nothing special; parallax is measured on the points off the common line
  (a purely forward-moving pair has a small but positive parallax away from the image centre);
* points at infinity (huge depth, e.g. 1e30 against unit baselines): parallax and baseline -> 0
  (they scale as baseline / depth), co-visibility as for identical cameras;
* a single valid pixel: it counts only when it lies on the sampling grid; then parallax is that
  one point's angle (if it is mutually visible) and co-visibility 0 or 1 over it, else as below;
* no valid pixel in a frame (depth all invalid, frame not lost): its pairs get parallax 0 and
  co-visibility 0 (no mutually valid point), its confidence term ``a`` is 0, and if no frame has
  a valid pixel the baseline uses the centre-distance fallback above (0 for identical cameras);
* a zero translation: ``pose_encoding`` gives a zero direction, ``head_corr_trans`` counts an
  undefined direction as 0.

Precision and evaluation: everything runs in float64. Parallax and co-visibility are evaluated
by a compiled kernel (:mod:`geocond_core.learn.covisibility_kernel`, numba), one pass per directed
pair over its samples; the rest is vectorised numpy. The kernel is compiled on its first use on a
machine and cached (:func:`warm_up` does it ahead of time).

Range: the computation squares translations, depths and pixel rays ``K^-1 x`` in float64, so
inputs beyond about 1e150 in magnitude (or focal lengths below about 1e-150) overflow. Then
:func:`conditioning_features` raises ``ValueError`` naming the affected features instead of
returning NaN / inf, so no NaN ever reaches the head (which also refuses non-finite inputs
itself, :meth:`geocond_core.learn.head.GeoCondModel.inputs`). Finite but absurd features (a baseline of
1e29 from depths of 1e-30) are valid features; the head saturates its standardised inputs
(:data:`geocond_core.learn.head.INPUT_CLIP`).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from geocond_core.geometry import camera_centers, invert_se3, matrix_to_quat, pixel_grid
from geocond_core.learn.config import FEATURE_NAMES, PSI_NAMES
from geocond_core.learn.covisibility_kernel import middle_pair, parallax_covisibility
from geocond_core.prediction import Prediction

__all__ = [
    "FEATURE_NAMES",
    "PSI_NAMES",
    "LOST_PAIR_FEATURES",
    "DEFAULT_STRIDE",
    "DEFAULT_DEPTH_RTOL",
    "all_pairs",
    "conditioning_features",
    "pose_encoding",
    "warm_up",
]

LOST_PAIR_FEATURES: dict[str, float] = {
    "parallax": 0.0,
    "covisibility": 0.0,
    "baseline": 0.0,
    "rel_rotation": 180.0,
    "head_corr_rot": 180.0,
    "head_corr_trans": 180.0,
}
"""Values used for pairs with a lost frame (``native_conf`` is computed normally)."""

DEFAULT_STRIDE: int = 8
"""Default pixel stride: 49 x 65 = 3185 samples per 392 x 518 frame. A 5-frame tuple (10 pairs)
takes about 1.5-2 ms on the 2-core host (``benchmarks/bench_features.py``), and on the benchmark
scene parallax / co-visibility stay within 0.03 deg / 0.006 of the every-pixel values."""
DEFAULT_DEPTH_RTOL: float = 0.05
"""Default relative depth tolerance of the co-visibility test."""


def all_pairs(S: int) -> np.ndarray:
    """All unordered pairs ``(i, j)``, ``i < j``, of ``S`` frames in lexicographic order, ``(S(S-1)/2, 2)`` int64."""
    if int(S) != S or S < 0:
        raise ValueError(f"S: expected a non-negative integer, got {S!r}")
    return _all_pairs(int(S)).copy()


@lru_cache(maxsize=64)
def _all_pairs(S: int) -> np.ndarray:
    i, j = np.triu_indices(S, k=1)
    out = np.stack([i, j], axis=1).astype(np.int64)
    out.setflags(write=False)
    return out


def _check_pairs(pairs: object, S: int) -> np.ndarray:
    p = np.asarray(pairs)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"pairs: expected shape (P, 2), got {tuple(p.shape)}")
    if p.size and p.dtype.kind not in "iu":
        raise ValueError(f"pairs: expected integer frame indices, got dtype {p.dtype}")
    p = p.astype(np.int64)
    if p.size:
        if p.min() < 0 or p.max() >= S:
            raise ValueError(f"pairs: indices must lie in [0, {S}), got range [{p.min()}, {p.max()}]")
        same = p[:, 0] == p[:, 1]
        if same.any():
            raise ValueError(f"pairs: row {int(np.argmax(same))} pairs frame {int(p[same][0, 0])} with itself")
    return p


def _angle_deg(M: np.ndarray) -> np.ndarray:
    """Rotation angle in degrees of ``(*, 3, 3)`` rotations: ``atan2(|vee(M - M^T)| / 2, (tr M - 1) / 2)``
    (as :func:`geocond_core.geometry.rotation_angle_deg`)."""
    c = (np.trace(M, axis1=-2, axis2=-1) - 1.0) / 2.0
    w = np.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], axis=-1)
    return np.degrees(np.arctan2(np.sqrt((w * w).sum(axis=-1)) / 2.0, c))


def _pose_features(E: np.ndarray, E0: np.ndarray | None, p: np.ndarray) -> np.ndarray:
    """``(P, 3)``: rel_rotation, head_corr_rot, head_corr_trans (degrees) of pairs ``p`` from the last
    (``E``) and first (``E0``, ``None`` when ``L == 1``: corrections 0) camera-head iterations
    ``(S, 4, 4)``; both iterations in one batched pass."""
    out = np.zeros((p.shape[0], 3))
    G = E[None] if E0 is None else np.stack([E, E0])  # (G, S, 4, 4)
    R, t = G[..., :3, :3], G[..., :3, 3]
    i, j = p[:, 0], p[:, 1]
    R_ij = R[:, j] @ np.swapaxes(R[:, i], -1, -2)  # (G, P, 3, 3): R_j R_i^T
    out[:, 0] = _angle_deg(R_ij[0])
    if E0 is None:
        return out
    out[:, 1] = _angle_deg(np.swapaxes(R_ij[1], -1, -2) @ R_ij[0])  # d_R(R_ij first, R_ij last)
    # t_ij = t_j - R_ij t_i and t_ji = t_i - R_ij^T t_j, per iteration: (2, G, P, 3)
    tt = np.stack([t[:, j] - np.einsum("gpab,gpb->gpa", R_ij, t[:, i]),
                   t[:, i] - np.einsum("gpba,gpb->gpa", R_ij, t[:, j])])
    a, b = tt[:, 1], tt[:, 0]  # first and last iteration, both directions
    cr = np.cross(a, b)
    ang = np.degrees(np.arctan2(np.sqrt((cr * cr).sum(axis=-1)), (a * b).sum(axis=-1)))
    undefined = ~(a.any(axis=-1) & b.any(axis=-1))  # a zero translation has no direction: 0
    ang[undefined] = 0.0
    out[:, 2] = 0.5 * (ang[0] + ang[1])
    return out


def conditioning_features(
    pred: Prediction,
    pairs: np.ndarray | None = None,
    stride: int = DEFAULT_STRIDE,
    depth_rtol: float = DEFAULT_DEPTH_RTOL,
) -> tuple[np.ndarray, np.ndarray]:
    """Conditioning features ``phi`` for pairs of frames of one prediction.

    Args:
        pred: the backbone pass (:class:`~geocond_core.prediction.Prediction`).
        pairs: ``(P, 2)`` integer frame *indices* (positions in the tuple, not frame ids);
            default :func:`all_pairs` ``(pred.S)``.
        stride: pixel stride of the sampling grid (positive int).
        depth_rtol: relative depth tolerance of the co-visibility test (> 0).

    Returns:
        ``pairs (P, 2)`` int64 and ``phi (P, 7)`` float64 with columns :data:`FEATURE_NAMES`
        (definitions in the module docstring). Deterministic, finite.

    Raises:
        ValueError: bad ``pairs`` / ``stride`` / ``depth_rtol``; or inputs so large (or focal
            lengths so small) that float64 overflows (see "Degenerate geometry" in the module
            docstring) -- the message names the affected features, no NaN / inf is returned.
    """
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        p, phi = _conditioning_features(pred, pairs, stride, depth_rtol)
    bad = ~np.isfinite(phi)
    if bad.any():
        cols = sorted({FEATURE_NAMES[c] for c in np.nonzero(bad)[1]}, key=FEATURE_NAMES.index)
        rows = np.flatnonzero(bad.any(axis=1))
        raise ValueError(f"pred: non-finite conditioning features {cols} for pairs {p[rows[:3]].tolist()}: "
                         f"translations, depths or 1 / focal length beyond the float64 range of the "
                         f"computation (|value| ~1e150)")
    return p, phi


def _conditioning_features(
    pred: Prediction,
    pairs: np.ndarray | None = None,
    stride: int = DEFAULT_STRIDE,
    depth_rtol: float = DEFAULT_DEPTH_RTOL,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`conditioning_features` without the float-range guard."""
    if not isinstance(pred, Prediction):
        raise TypeError(f"pred: expected a Prediction, got {type(pred).__name__}")
    S, H, W = pred.S, pred.H, pred.W
    p = all_pairs(S) if pairs is None else _check_pairs(pairs, S)
    if int(stride) != stride or stride < 1:
        raise ValueError(f"stride: expected a positive integer, got {stride!r}")
    if not (np.isfinite(depth_rtol) and depth_rtol > 0):
        raise ValueError(f"depth_rtol: expected a positive number, got {depth_rtol!r}")
    P = p.shape[0]
    phi = np.zeros((P, len(FEATURE_NAMES)), dtype=np.float64)
    if P == 0:
        return p, phi

    # ---- per-frame samples on the fixed grid ---------------------------------------------
    rows, cols = pixel_grid(H, W, int(stride))
    # the grid is regular (pixel_grid: start, stride): strided views, not index arrays
    sub = (slice(None), slice(int(rows[0]), None, int(stride)), slice(int(cols[0]), None, int(stride)))
    valid_s = pred.valid[sub].reshape(S, -1)  # (S, N)
    n_valid = valid_s.sum(axis=1)  # (S,)
    K = pred.intrinsics
    Kinv = np.linalg.inv(K)  # (S, 3, 3)
    E = pred.extrinsics
    E_inv = invert_se3(E)  # (S, 4, 4) world-from-camera

    # ---- parallax and co-visibility: one compiled pass over both directions of each pair ----
    phi[:, 0], phi[:, 1] = parallax_covisibility(pred.depth, pred.valid, bool(pred.valid.all()), p,
                                                 (int(rows[0]), int(cols[0]), int(stride), rows.size, cols.size),
                                                 K, Kinv, E, E_inv, float(depth_rtol))

    # ---- baseline ------------------------------------------------------------------------
    lost = pred.lost
    centres = camera_centers(E)
    dist = np.linalg.norm(centres[p[:, 0]] - centres[p[:, 1]], axis=1)
    dv = pred.depth[sub].reshape(S, -1)[valid_s]  # a fresh copy (float32 where the depth is)
    if dv.size:
        lo, hi = middle_pair(dv)  # = np.median of the valid sampled depths
        scale = 0.5 * (lo + hi) if dv.size % 2 == 0 else hi
    else:
        ok = np.flatnonzero(~lost)
        allp = all_pairs(ok.size)
        scale = (
            float(np.mean(np.linalg.norm(centres[ok[allp[:, 0]]] - centres[ok[allp[:, 1]]], axis=1)))
            if allp.size
            else 0.0
        )
    phi[:, 2] = dist / scale if scale > 0 else 0.0

    # ---- rotation and camera-head corrections ---------------------------------------------
    phi[:, 3:6] = _pose_features(E, pred.iterations[0] if pred.L > 1 else None, p)

    # ---- native confidence ----------------------------------------------------------------
    conf_s = pred.confidence[sub].reshape(S, -1).astype(np.float64)
    a = np.where(n_valid > 0, (conf_s * valid_s).sum(axis=1) / np.maximum(n_valid, 1), 0.0)
    phi[:, 6] = -0.5 * (a[p[:, 0]] + a[p[:, 1]])

    # ---- lost frames ----------------------------------------------------------------------
    bad = lost[p[:, 0]] | lost[p[:, 1]]
    if bad.any():
        for k, name in enumerate(FEATURE_NAMES):
            if name in LOST_PAIR_FEATURES:
                phi[bad, k] = LOST_PAIR_FEATURES[name]
    return p, phi


def pose_encoding(T_ij: np.ndarray) -> np.ndarray:
    """Pose encoding ``psi(T_ij) = (q, t / ||t||)``: ``(*, 4, 4)`` -> ``(*, 7)`` float64.

    ``q`` is the unit quaternion ``(x, y, z, w)`` of ``R_ij`` with ``w >= 0``; the translation
    is normalised to unit length (all zeros where it is exactly zero). Columns
    :data:`PSI_NAMES`.
    """
    T = np.asarray(T_ij, dtype=np.float64)
    if T.ndim < 2 or T.shape[-2:] != (4, 4):
        raise ValueError(f"T_ij: expected shape (*, 4, 4), got {tuple(T.shape)}")
    if not np.isfinite(T).all():
        raise ValueError("T_ij: non-finite values")
    q = matrix_to_quat(T[..., :3, :3])
    t = T[..., :3, 3]
    n = np.linalg.norm(t, axis=-1, keepdims=True)
    tu = np.where(n > 0, t / np.where(n > 0, n, 1.0), 0.0)
    return np.concatenate([q, tu], axis=-1)


def warm_up() -> None:
    """Compile (first use on a machine: about 20 s; cached in ``__pycache__``) or load from the cache
    (about 0.4 s) the compiled kernel of :func:`conditioning_features`, for the arrays a
    :class:`~geocond_core.prediction.Prediction` holds (owned C-contiguous depth, or a view of a
    received message's buffer): a node calls it before its first message."""
    E = np.tile(np.eye(4), (2, 1, 1))
    E[1, 0, 3] = 0.1
    K = np.array([[8.0, 0.0, 3.5], [0.0, 8.0, 3.5], [0.0, 0.0, 1.0]])
    frames = np.ones((2, 80), np.float32)  # 64 values per frame and a gap: as a message's frames lie
    strided = np.ndarray((2, 8, 8), np.float32, buffer=frames.tobytes(), strides=(320, 32, 4))
    for depth in (np.ones((2, 8, 8), np.float32), strided):  # the two array layouts a Prediction holds
        conditioning_features(Prediction.from_arrays(E, K, depth), stride=2)
