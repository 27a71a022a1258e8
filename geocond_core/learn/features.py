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

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from geocond_core.geometry import camera_centers, invert_se3, matrix_to_quat, pixel_grid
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
"""Default pixel stride: 49 x 65 = 3185 samples per 392 x 518 frame. A 5-frame tuple (10 pairs)
takes about 5-6 ms of CPU on the shared 2-core host (``benchmarks/bench_features.py``: its
``cpu_median_ms``; the wall clock depends on the load), and on the benchmark scene parallax /
co-visibility stay within 0.03 deg / 0.006 of the every-pixel values."""
DEFAULT_DEPTH_RTOL: float = 0.05
"""Default relative depth tolerance of the co-visibility test."""
_CHUNK_ELEMENTS = 1 << 21
"""Pairs are processed in chunks of about this many (directed pair, sample) elements."""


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


def _middle_pair(v: np.ndarray) -> tuple[float, float]:
    """The two middle order statistics ``(v_lo, v_hi)``, ``lo = (n - 1) // 2``, ``hi = n // 2``, of a
    non-empty 1-D float array (reordered in place; equal for odd ``n``)."""
    n = v.size
    hi = n // 2
    v.partition(hi)
    top = float(v[hi])
    return (float(v[:hi].max()), top) if n % 2 == 0 else (top, top)


def _parallax_covisibility(
    pred: Prediction,
    p: np.ndarray,
    grid: "_Grid",
    depth_rtol: float,
    E_inv: np.ndarray,
    Kinv: np.ndarray,
    dense: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """Parallax (deg) and co-visibility of pairs ``p (P, 2)`` from the per-frame grid samples of
    ``grid`` (:class:`_Grid`, ``N`` samples per frame in row-major order).

    Both directions of every pair are processed together (row ``2k`` is ``i -> j`` of pair ``k``,
    row ``2k + 1`` is ``j -> i``). Per directed pair ``a -> b`` the work that depends on the pair is
    two small matrix products over frame a's samples (the float32 projection into b, and
    ``X . c_b``); everything after is element-wise over all ``(2P, N)`` samples at once, the
    triangulation angles only at the mutually valid samples. Each pair's result depends only on
    that pair (so chunking does not change it)."""
    H, W = pred.H, pred.W
    K, E = pred.intrinsics, pred.extrinsics
    P = p.shape[0]
    N = grid.n
    src = p.reshape(-1)
    dst = p[:, ::-1].reshape(-1)
    T_ab = E[dst] @ E_inv[src]  # (2P, 4, 4) camera a -> camera b
    R_ab, t_ab = T_ab[:, :3, :3], T_ab[:, :3, 3]
    # pixel of b (homogeneous, times depth): z_b [u_b, v_b, 1] = M (d_a pix) + K_b t_ab
    M = K[dst] @ R_ab @ Kinv[src]  # (2P, 3, 3)
    off = np.einsum("dij,dj->di", K[dst], t_ab)  # (2P, 3)
    # The projection runs in float32: it only decides the nearest pixel (float32 resolves 3e-5 px
    # at 500 px) and the 5 % depth test; the parallax below stays float64 (it cancels). Inputs whose
    # projection could leave the float32 range (|M| * pixel * depth + |K t| > 1e30) use float64.
    bound = (float(np.abs(M).max()) * (max(H, W) + 1.0) * 3.0 * grid.depth_max + float(np.abs(off).max()))
    f32 = bool(bound < 1e30)
    ft = np.float32 if f32 else np.float64
    A = np.concatenate([M, off[:, :, None]], axis=2).astype(ft)  # (2P, 3, 4): [M | K_b t_ab]
    pix4 = grid.pixd4_32 if f32 else grid.pixd4_64  # (S, 4, N): [d u, d v, d, 1] of each frame
    q = np.empty((2 * P, 3, N), ft)
    for r in range(2 * P):  # one small GEMM per directed pair: no (2P, 4, N) gathered copy
        np.matmul(A[r], pix4[src[r]], out=q[r])
    hz, u, v = q[:, 2], q[:, 0], q[:, 1]  # hz: z in camera b; u, v: times z, divided next
    inside = hz > 0.0
    inv_z = np.reciprocal(hz)  # behind camera b (or at z = 0) the products are unused: never inside
    u *= inv_z
    v *= inv_z
    inside &= u >= -0.5
    inside &= u < W - 0.5
    inside &= v >= -0.5
    inside &= v < H - 0.5
    inside &= grid.valid[src]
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
    frac = agree.sum(axis=1) / np.maximum(grid.n_valid[src], 1)
    covis = 0.5 * (frac[0::2] + frac[1::2])

    # ---- parallax: angle between X - c_a and X - c_b in camera a, pooled over directions ---
    # X = d * r (r = K_a^-1 pix), c = centre of b in camera a = -R_ab^T t_ab:
    # X . c = (d pix) . (K_a^-T c); |X x c| = sqrt(|X|^2 |c|^2 - (X . c)^2); X . (X - c) = |X|^2 - X . c.
    c_in_a = -np.einsum("dji,dj->di", R_ab, t_ab)  # (2P, 3)
    w = np.einsum("dji,dj->di", Kinv[src], c_in_a)  # (2P, 3)
    c2 = np.einsum("di,di->d", c_in_a, c_in_a)  # (2P,)
    rc_full = np.empty((2 * P, N))
    for r in range(2 * P):
        np.matmul(w[r], grid.pixd4_64[src[r], :3], out=rc_full[r])
    idx = np.flatnonzero(mutual)  # the mutually valid samples, row by row (a pair's two rows adjacent)
    counts = mutual.sum(axis=1)
    rc = rc_full.reshape(-1).take(idx)  # X . c
    x2 = grid.rays2[src].reshape(-1).take(idx)  # |X|^2
    sin_part = x2 * np.repeat(c2, counts)
    sin_part -= rc * rc
    np.maximum(sin_part, 0.0, out=sin_part)
    np.sqrt(sin_part, out=sin_part)  # |X x c| = |X x (X - c)| >= 0
    sin_part += 0.0  # -0.0 -> +0.0
    np.subtract(x2, rc, out=x2)  # X . (X - c)
    # angle = atan2(sin, cos) is decreasing in cot = cos / sin (+inf: angle 0, -inf: 180 deg; 0 / 0,
    # X at a camera centre, counts as angle 0 like atan2(0, 0)): the median angle is the angle of
    # the middle cot order statistics, so atan2 runs twice per pair, not once per sample
    with np.errstate(divide="ignore", invalid="ignore"):
        cot = np.divide(x2, sin_part, out=x2)
    np.fmin(cot, np.inf, out=cot)  # NaN (0 / 0) -> +inf
    ends = np.cumsum(counts.reshape(P, 2).sum(axis=1))
    med = np.zeros(P)
    start = 0
    for k in range(P):  # pair k's pooled samples: the two middle order statistics of cot
        end = int(ends[k])
        if end > start:
            c_lo, c_hi = _middle_pair(cot[start:end])
            med[k] = 0.5 * (math.atan2(1.0, c_lo) + math.atan2(1.0, c_hi))
        start = end
    return np.degrees(med), covis


@dataclass(frozen=True)
class _Grid:
    """Per-frame samples on the fixed grid, shared by every pair: ``n`` samples per frame (row-major),
    ``valid (S, n)``, ``depth (S, n)`` float64 (0 where not valid), ``n_valid (S,)``,
    ``pixd4_64 / pixd4_32 (S, 4, n)`` = ``[d u, d v, d, 1]`` (pixel times depth, homogeneous),
    ``rays2 (S, n)`` = ``|X|^2 = d^2 |K^-1 [u, v, 1]|^2``, ``depth_max``."""

    n: int
    valid: np.ndarray
    depth: np.ndarray
    n_valid: np.ndarray
    pixd4_64: np.ndarray
    pixd4_32: np.ndarray
    rays2: np.ndarray
    depth_max: float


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
    depth32 = np.where(valid_s, pred.depth[sub].reshape(S, -1), np.float32(0.0))  # (S, N) float32
    depth_s = depth32.astype(np.float64)
    conf_s = pred.confidence[sub].reshape(S, -1).astype(np.float64)
    n_valid = valid_s.sum(axis=1)  # (S,)
    N = depth_s.shape[1]

    K = pred.intrinsics
    Kinv = np.linalg.inv(K)  # (S, 3, 3)
    E = pred.extrinsics
    E_inv = invert_se3(E)  # (S, 4, 4) world-from-camera
    dense = bool(pred.valid.all())
    d_grid = depth_s.reshape(S, rows.size, cols.size)
    pixd = np.empty((S, 4, N))  # [d u, d v, d, 1]
    pixd_grid = pixd.reshape(S, 4, rows.size, cols.size)  # a view
    np.multiply(d_grid, cols.astype(np.float64), out=pixd_grid[:, 0])
    np.multiply(d_grid, rows.astype(np.float64)[:, None], out=pixd_grid[:, 1])
    pixd[:, 2] = depth_s
    pixd[:, 3] = 1.0
    # |X|^2 = |K^-1 (d pix)|^2 (K^-1 applied to the depth-scaled pixel: X itself)
    X = np.matmul(Kinv, pixd[:, :3])  # (S, 3, N)
    X *= X
    grid = _Grid(n=N, valid=valid_s, depth=depth_s, n_valid=n_valid, pixd4_64=pixd,
                 pixd4_32=pixd.astype(np.float32), rays2=X.sum(axis=1), depth_max=float(depth_s.max(initial=0.0)))

    # ---- parallax and co-visibility, in chunks of pairs bounding the working memory -------
    chunk = max(1, _CHUNK_ELEMENTS // (2 * N))
    for k0 in range(0, P, chunk):
        sl = slice(k0, min(P, k0 + chunk))
        phi[sl, 0], phi[sl, 1] = _parallax_covisibility(pred, p[sl], grid, float(depth_rtol), E_inv, Kinv, dense)

    # ---- baseline ------------------------------------------------------------------------
    lost = pred.lost
    centres = camera_centers(E)
    dist = np.linalg.norm(centres[p[:, 0]] - centres[p[:, 1]], axis=1)
    dv = depth32[valid_s]  # float32: the same order statistics as the float64 samples, half the bytes
    if dv.size:
        lo, hi = _middle_pair(dv)  # = np.median(depth_s[valid_s]) (dv is a fresh copy)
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
