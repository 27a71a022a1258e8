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

Precision: the projection of the co-visibility test (nearest pixel, 5 % depth agreement) runs in
float32 (3e-5 px at 500 px; it decides only which pixel a point lands on), everything else in
float64; a projection that could leave the float32 range runs in float64 as well.

Range: the computation squares translations, depths and pixel rays ``K^-1 x`` in float64, so
inputs beyond about 1e150 in magnitude (or focal lengths below about 1e-150) overflow. Then
:func:`conditioning_features` raises ``ValueError`` naming the affected features instead of
returning NaN / inf, so no NaN ever reaches the head (which also refuses non-finite inputs
itself, :meth:`geocond_core.learn.head.GeoCondModel.inputs`). Finite but absurd features (a baseline of
1e29 from depths of 1e-30) are valid features; the head saturates its standardised inputs
(:data:`geocond_core.learn.head.INPUT_CLIP`).
"""

from __future__ import annotations

import numpy as np

from geocond_core.geometry import (
    camera_centers,
    invert_se3,
    matrix_to_quat,
    pixel_grid,
    relative_poses,
    rotation_angle_deg,
    rotation_error_deg,
    translation_angle_deg,
)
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
]

FEATURE_NAMES: tuple[str, ...] = (
    "parallax",
    "covisibility",
    "baseline",
    "rel_rotation",
    "head_corr_rot",
    "head_corr_trans",
    "native_conf",
)
"""Order of the columns of ``phi`` (paper Eq. 4)."""

PSI_NAMES: tuple[str, ...] = ("qx", "qy", "qz", "qw", "tx", "ty", "tz")
"""Order of the columns of :func:`pose_encoding`."""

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
"""Default pixel stride: 49 x 65 = 3185 samples per 392 x 518 frame. On the 2-core CPU a
5-frame tuple (10 pairs) takes 2-4 ms (it varies with the CPU), and on the benchmark scene
parallax / co-visibility stay within 0.03 deg / 0.006 of the every-pixel values
(``benchmarks/bench_features.py``)."""
DEFAULT_DEPTH_RTOL: float = 0.05
"""Default relative depth tolerance of the co-visibility test."""
_CHUNK_ELEMENTS = 1 << 21
"""Pairs are processed in chunks of about this many (directed pair, sample) elements."""


def all_pairs(S: int) -> np.ndarray:
    """All unordered pairs ``(i, j)``, ``i < j``, of ``S`` frames in lexicographic order, ``(S(S-1)/2, 2)`` int64."""
    if int(S) != S or S < 0:
        raise ValueError(f"S: expected a non-negative integer, got {S!r}")
    i, j = np.triu_indices(int(S), k=1)
    return np.stack([i, j], axis=1).astype(np.int64)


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


def _masked_median(values: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row-wise median of ``values[mask]`` for ``(R, N)`` arrays; returns (median, count), 0 if empty."""
    v = np.where(mask, values, np.inf)
    v.sort(axis=1)
    n = mask.sum(axis=1)
    lo = np.maximum((n - 1) // 2, 0)
    hi = np.maximum(n // 2, 0)
    rows = np.arange(v.shape[0])
    med = 0.5 * (v[rows, lo] + v[rows, hi])
    return np.where(n > 0, med, 0.0), n


def _median_inplace(v: np.ndarray) -> float:
    """Median of a non-empty 1-D float array (reordered in place): the mean of the two middle order
    statistics, ``0.5 * (v_lo + v_hi)``, exactly as from a sorted copy; one selection, not a sort."""
    n = v.size
    hi = n // 2
    v.partition(hi)
    top = v[hi]
    return float(0.5 * (v[:hi].max() + top)) if n % 2 == 0 else float(top)


def _affine_on_grid(A: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """``A[..., 0] u + A[..., 1] v + A[..., 2]`` at every grid pixel ``(u, v) = (cols[c], rows[r])``.

    ``A (..., 3)``, ``rows (R,)``, ``cols (C,)`` -> ``(..., R * C)``, samples in row-major order.
    Separable: a row term and a column term, then one full-size addition."""
    row_term = A[..., 1:2] * rows + A[..., 2:3]  # (..., R)
    col_term = A[..., 0:1] * cols  # (..., C)
    return (row_term[..., :, None] + col_term[..., None, :]).reshape(*A.shape[:-1], rows.size * cols.size)


def _parallax_covisibility(
    pred: Prediction,
    p: np.ndarray,
    rows: np.ndarray,
    cols: np.ndarray,
    depth_s: np.ndarray,
    valid_s: np.ndarray,
    n_valid: np.ndarray,
    Kinv: np.ndarray,
    depth_rtol: float,
    E_inv: np.ndarray,
    rays2_s: np.ndarray,
    depth32: np.ndarray,
    rows32: np.ndarray,
    cols32: np.ndarray,
    dense: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """Parallax (deg) and co-visibility of pairs ``p (P, 2)`` from the grid samples ``(S, N)``,
    ``N = R * C`` of the float ``rows (R,)`` x ``cols (C,)`` grid in row-major order.

    ``E_inv (S, 4, 4)`` are the frames' world-from-camera transforms and ``rays2_s (S, N)`` the
    squared lengths ``d^2 |K^-1 pix|^2`` of the sampled points (both per frame, computed once by
    the caller). Every element-wise step is the same operation in the same order as the direct
    formulas below, so the features do not depend on chunking or on these shortcuts; the work is
    done in place on few full-size ``(2P, N)`` buffers, and the triangulation angles only at the
    mutually valid samples (the median needs nothing else)."""
    H, W = pred.H, pred.W
    K, E = pred.intrinsics, pred.extrinsics
    P = p.shape[0]
    # Homogeneous pixels (u, v, 1) are applied as u * A[:, 0] + v * A[:, 1] + A[:, 2] on the
    # separable grid (_affine_on_grid), not by multi-threaded BLAS on skinny products (slower here).
    # ---- directed pairs a -> b: both orientations of every pair --------------------------
    # interleaved: row 2k is i -> j of pair k, row 2k + 1 is j -> i (a pair's rows are adjacent)
    src = p.reshape(-1)
    dst = p[:, ::-1].reshape(-1)
    T_ab = E[dst] @ E_inv[src]  # (2P, 4, 4) camera a -> camera b
    R_ab, t_ab = T_ab[:, :3, :3], T_ab[:, :3, 3]
    # pixel of b (homogeneous, times depth): z_b [u_b, v_b, 1] = d_a * M pix + K_b t_ab
    M = K[dst] @ R_ab @ Kinv[src]  # (2P, 3, 3)
    off = np.einsum("dij,dj->di", K[dst], t_ab)  # (2P, 3)
    # The projection runs in float32: it only decides the nearest pixel (float32 resolves 3e-5 px
    # at 500 px) and the 5 % depth test; the parallax below stays float64 (it cancels). Inputs whose
    # projection could leave the float32 range (|M| * pixel * depth + |K t| > 1e30) use float64.
    bound = (float(np.abs(M).max()) * (max(H, W) + 1.0) * 3.0 * float(depth_s.max(initial=0.0))
             + float(np.abs(off).max()))
    f32 = bool(bound < 1e30)
    ft = np.float32 if f32 else np.float64
    q = _affine_on_grid(M.astype(ft), rows32 if f32 else rows, cols32 if f32 else cols)  # (2P, 3, N) = M [u, v, 1]^T
    q *= (depth32 if f32 else depth_s)[src][:, None, :]  # then in place:
    q += off.astype(ft)[:, :, None]
    hz, u, v = q[:, 2], q[:, 0], q[:, 1]  # hz: z in camera b; u, v: times z, divided next
    front = hz > 0.0
    inv_z = np.reciprocal(hz)  # behind camera b (or at z = 0) the products are unused: never inside
    u *= inv_z
    v *= inv_z
    inside = front & (u >= -0.5)
    inside &= u < W - 0.5
    inside &= v >= -0.5
    inside &= v < H - 0.5
    inside &= valid_s[src]
    # nearest pixel of b as a flat index into the (S, H, W) maps; inside, rint(u) lies in
    # [0, W - 1] and rint(v) in [0, H - 1]; outside the index is clipped (its lookups are unused)
    np.rint(u, out=u)
    np.rint(v, out=v)
    if pred.S * H * W <= (2**24 if f32 else 2**53):  # integers are exact in the float type
        v *= W
        v += u
        v += (dst * (H * W)).astype(ft)[:, None]
        lin = v.astype(np.intp)
    else:
        lin = (dst[:, None] * H + v.astype(np.intp)) * W + u.astype(np.intp)
    mutual = inside
    if not dense:  # (every pixel valid: the lookup would be all True)
        mutual &= pred.valid.reshape(-1).take(lin, mode="clip")
    D_b = pred.depth.reshape(-1).take(lin, mode="clip")
    np.subtract(hz, D_b, out=hz)
    np.abs(hz, out=hz)
    D_b = D_b.astype(ft, copy=False)
    D_b *= ft(depth_rtol)
    agree = hz <= D_b
    agree &= mutual

    # ---- co-visibility --------------------------------------------------------------------
    frac = agree.sum(axis=1) / np.maximum(n_valid[src], 1)
    covis = 0.5 * (frac[0::2] + frac[1::2])

    # ---- parallax: angle between X - c_a and X - c_b in camera a, pooled over directions ---
    # X = d * r (r = K_a^-1 pix), c = centre of b in camera a = -R_ab^T t_ab; only at the
    # mutually valid samples (their median is the feature).
    c_in_a = -np.einsum("dji,dj->di", R_ab, t_ab)  # (2P, 3)
    w = np.einsum("dji,dj->di", Kinv[src], c_in_a)  # (2P, 3): r . c = pix . (K^-T c)
    c2 = np.einsum("di,di->d", c_in_a, c_in_a)  # (2P,)
    # the mutually valid samples, pair by pair (rows 2k, 2k + 1 pooled), by sequential masking
    rc = depth_s[src][mutual]
    rc *= _affine_on_grid(w, rows, cols)[mutual]  # X . c
    x2 = rays2_s[src][mutual]  # |X|^2
    counts = mutual.sum(axis=1)
    sin_part = x2 * np.repeat(c2, counts)
    sin_part -= rc * rc
    np.maximum(sin_part, 0.0, out=sin_part)
    np.sqrt(sin_part, out=sin_part)  # |X x c| = |X x (X - c)|
    np.subtract(x2, rc, out=x2)  # X . (X - c)
    ang = np.arctan2(sin_part, x2)  # radians; the median is converted, not every sample
    ends = np.cumsum(counts.reshape(P, 2).sum(axis=1))
    med = np.zeros(P)
    start = 0
    for k in range(P):  # the median of pair k's pooled angles (the same order statistics as a sort)
        end = int(ends[k])
        n = end - start
        if n:
            med[k] = _median_inplace(ang[start:end])
        start = end
    return np.degrees(med), covis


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
    depth32 = np.where(valid_s, pred.depth[sub].reshape(S, -1), np.float32(0.0))  # (S, N) float32
    depth_s = depth32.astype(np.float64)
    conf_s = pred.confidence[sub].reshape(S, -1).astype(np.float64)
    n_valid = valid_s.sum(axis=1)  # (S,)

    K = pred.intrinsics
    Kinv = np.linalg.inv(K)  # (S, 3, 3)
    E = pred.extrinsics

    # ---- parallax and co-visibility, in chunks of pairs bounding the working memory -------
    rows_f, cols_f = rows.astype(np.float64), cols.astype(np.float64)
    rows32, cols32 = rows.astype(np.float32), cols.astype(np.float32)
    E_inv = invert_se3(E)  # (S, 4, 4) world-from-camera
    dense = bool(pred.valid.all())
    rays = _affine_on_grid(Kinv, rows_f, cols_f)  # (S, 3, N) K^-1 pix
    rays2_s = (depth_s * depth_s) * (rays * rays).sum(axis=1)  # (S, N) |X|^2 of the samples
    chunk = max(1, _CHUNK_ELEMENTS // (2 * depth_s.shape[1]))
    for k0 in range(0, P, chunk):
        sl = slice(k0, min(P, k0 + chunk))
        phi[sl, 0], phi[sl, 1] = _parallax_covisibility(
            pred, p[sl], rows_f, cols_f, depth_s, valid_s, n_valid, Kinv, float(depth_rtol), E_inv, rays2_s,
            depth32, rows32, cols32, dense,
        )

    # ---- baseline ------------------------------------------------------------------------
    lost = pred.lost
    centres = camera_centers(E)
    dist = np.linalg.norm(centres[p[:, 0]] - centres[p[:, 1]], axis=1)
    dv = depth_s[valid_s]
    if dv.size:
        scale = _median_inplace(dv)  # = np.median(dv) (dv is a fresh copy)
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
    T1 = relative_poses(E, np.concatenate([p, p[:, ::-1]]))  # (2P, 4, 4): ij then ji
    phi[:, 3] = rotation_angle_deg(T1[:P])
    if pred.L > 1:
        It = pred.iterations
        T0 = relative_poses(It[0], np.concatenate([p, p[:, ::-1]]))  # (2P, 4, 4)
        phi[:, 4] = rotation_error_deg(T0[:P], T1[:P])
        dt = translation_angle_deg(T0[:, :3, 3], T1[:, :3, 3], undefined=0.0)
        phi[:, 5] = 0.5 * (dt[:P] + dt[P:])

    # ---- native confidence ----------------------------------------------------------------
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
