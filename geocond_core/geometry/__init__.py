"""SE(3) / SO(3) helpers, relative poses, pose errors, quaternions and (un)projection.

Conventions (binding, see ``docs/conventions.md``):

* Extrinsics ``T`` are camera-from-world (world-to-camera) rigid transforms, ``(*, 4, 4)``
  float64, OpenCV camera axes (x right, y down, z forward): ``x_cam = R x_world + t``.
* Relative pose of a pair (i, j): ``T_ij = T_j @ inv(T_i)`` maps camera-i coordinates to
  camera-j coordinates.
* Intrinsics ``K`` are ``(*, 3, 3)`` pinhole matrices in pixels. Pixel ``(row r, col c)`` of a
  depth map has image coordinates ``(u, v) = (c, r)``: pixel centres sit on integers (OpenCV).
* Angles are degrees at every public interface (rotation vectors for Rodrigues are radians,
  as is standard). Quaternions are ``(x, y, z, w)`` (ROS / VGGT order).
* Errors (Hartley & Zisserman; paper Eq. 3): ``d_R(R1, R2) = arccos((tr(R1^T R2) - 1) / 2)``,
  ``d_t(t1, t2)`` = angle between the vectors (sign-sensitive), ``e = max(d_R, d_t)``. They
  are evaluated with the numerically stable ``atan2`` forms (identical values, accurate near 0
  and 180 degrees).

Every function broadcasts over leading batch dimensions ``*``.
"""

from __future__ import annotations

import numpy as np

from geocond_core.checks import as_float64 as _as_f64
from geocond_core.checks import check_trailing_shape as _check_last
from geocond_core.checks import rotation_block as _rot

__all__ = [
    "invert_se3",
    "make_se3",
    "relative_pose",
    "relative_poses",
    "rotation_error_deg",
    "rotation_angle_deg",
    "translation_angle_deg",
    "pose_error_deg",
    "quat_to_matrix",
    "matrix_to_quat",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "so3_exp",
    "so3_log",
    "skew",
    "project_to_so3",
    "camera_centers",
    "look_at",
    "pixel_grid",
    "unproject_depth",
    "project_points",
    "reprojection_errors",
    "transform_points",
]


# --------------------------------------------------------------------------- SE(3)
def make_se3(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Stack rotation ``(*, 3, 3)`` and translation ``(*, 3)`` into ``(*, 4, 4)``."""
    R = _as_f64("R", R, (3, 3))
    t = _as_f64("t", t, (3,))
    batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(batch + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_se3(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms ``(*, 4, 4)``: ``[R^T, -R^T t]`` (exact, no matrix inverse)."""
    T = _as_f64("T", T, (4, 4))
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_se3(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def relative_pose(T_i: np.ndarray, T_j: np.ndarray) -> np.ndarray:
    """Relative pose ``T_ij = T_j @ inv(T_i)`` (camera i -> camera j), ``(*, 4, 4)``.

    Args:
        T_i, T_j: camera-from-world extrinsics ``(*, 4, 4)`` (broadcast).
    """
    T_i = _as_f64("T_i", T_i, (4, 4))
    T_j = _as_f64("T_j", T_j, (4, 4))
    return T_j @ invert_se3(T_i)


def relative_poses(extrinsics: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """Relative poses ``T_ij`` for index pairs: extrinsics ``(..., S, 4, 4)``, pairs ``(P, 2)``.

    Returns ``(..., P, 4, 4)``; the leading dims (e.g. camera-head iterations) are kept.
    """
    E = _as_f64("extrinsics", extrinsics, (4, 4))
    if E.ndim < 3:
        raise ValueError(f"extrinsics: expected shape (*, S, 4, 4), got {tuple(E.shape)}")
    p = np.asarray(pairs)
    if p.ndim != 2 or p.shape[1] != 2 or (p.size and p.dtype.kind not in "iu"):
        raise ValueError(f"pairs: expected integer shape (P, 2), got {tuple(p.shape)} {p.dtype}")
    S = E.shape[-3]
    if p.size and (p.min() < 0 or p.max() >= S):
        raise ValueError(f"pairs: indices must lie in [0, {S}), got range [{p.min()}, {p.max()}]")
    return relative_pose(E[..., p[:, 0], :, :], E[..., p[:, 1], :, :])


def transform_points(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Apply rigid transforms ``(*, 4, 4)`` to points ``(*, N, 3)``: ``R X + t``."""
    T = _as_f64("T", T, (4, 4))
    X = _as_f64("X", X, (3,))
    return np.einsum("...ij,...nj->...ni", T[..., :3, :3], X) + T[..., None, :3, 3]


def camera_centers(T: np.ndarray) -> np.ndarray:
    """Camera centres in world coordinates ``c = -R^T t`` from extrinsics ``(*, 4, 4)`` -> ``(*, 3)``."""
    T = _as_f64("T", T, (4, 4))
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    return -np.einsum("...ji,...j->...i", R, t)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, -1.0, 0.0)) -> np.ndarray:
    """Camera-from-world extrinsic of a camera at ``eye`` looking at ``target``, ``(*, 4, 4)``.

    OpenCV axes: +z towards ``target``; ``up`` is the world direction that appears upwards in
    the image (camera +y, "down", is as close as possible to ``-up``). The default
    ``up = (0, -1, 0)`` makes world +y point down in the image, as in OpenCV. ``eye``,
    ``target``, ``up`` are ``(*, 3)`` world points/vectors.
    """
    eye = _as_f64("eye", eye, (3,))
    target = _as_f64("target", target, (3,))
    up = _as_f64("up", up, (3,))
    z = target - eye
    nz = np.linalg.norm(z, axis=-1, keepdims=True)
    if np.any(nz <= 0):
        raise ValueError("look_at: eye and target coincide")
    z = z / nz
    # OpenCV: x right, y down, z forward, right-handed (x = y cross z) with y as close to -up.
    x = np.cross(-up, z)
    nx = np.linalg.norm(x, axis=-1, keepdims=True)
    if np.any(nx <= 1e-12):
        raise ValueError("look_at: up is parallel to the viewing direction")
    x = x / nx
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=-2)  # rows: camera axes in world coordinates
    t = -np.einsum("...ij,...j->...i", R, eye)
    return make_se3(R, t)


# --------------------------------------------------------------------------- errors
def rotation_error_deg(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """Geodesic rotation error ``d_R = arccos((tr(R1^T R2) - 1) / 2)`` in degrees, ``(*)``.

    Accepts ``(*, 3, 3)`` rotations or ``(*, 4, 4)`` poses (rotation block used). Computed as
    ``atan2(||vee(M - M^T)|| / 2, (tr M - 1) / 2)`` with ``M = R1^T R2`` (same value, stable).
    """
    A = _rot("R1", R1)
    B = _rot("R2", R2)
    M = np.swapaxes(A, -1, -2) @ B
    return rotation_angle_deg(M)


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angle ``d_R(R, I)`` in [0, 180] degrees of ``(*, 3, 3)`` (or ``(*, 4, 4)``) input."""
    M = _rot("R", R)
    c = (np.trace(M, axis1=-2, axis2=-1) - 1.0) / 2.0
    w = np.stack(
        [M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], axis=-1
    )
    s = np.linalg.norm(w, axis=-1) / 2.0
    return np.degrees(np.arctan2(s, c))


def translation_angle_deg(
    t1: np.ndarray, t2: np.ndarray, *, eps: float = 0.0, undefined: float = np.nan
) -> np.ndarray:
    """Angle between translation vectors ``(*, 3)`` in [0, 180] degrees (sign-sensitive), ``(*)``.

    ``d_t = arccos(t1.t2 / (|t1| |t2|))`` evaluated as ``atan2(|t1 x t2|, t1.t2)``. Where either
    vector has norm ``<= eps`` the direction is undefined and ``undefined`` is returned
    (default NaN). Also accepts ``(*, 4, 4)`` poses (their translation columns).
    """
    a = np.asarray(t1, dtype=np.float64)
    b = np.asarray(t2, dtype=np.float64)
    if a.shape[-2:] == (4, 4):
        a = a[..., :3, 3]
    if b.shape[-2:] == (4, 4):
        b = b[..., :3, 3]
    _check_last("t1", a, (3,))
    _check_last("t2", b, (3,))
    cr = np.linalg.norm(np.cross(a, b), axis=-1)
    dot = np.sum(a * b, axis=-1)
    ang = np.degrees(np.arctan2(cr, dot))
    bad = (np.linalg.norm(a, axis=-1) <= eps) | (np.linalg.norm(b, axis=-1) <= eps)
    return np.where(bad, undefined, ang)


def pose_error_deg(T1: np.ndarray, T2: np.ndarray, *, return_components: bool = False):
    """Pose error ``e = max(d_R, d_t)`` in degrees between relative poses ``(*, 4, 4)``.

    Where a translation is exactly zero its direction is undefined: ``d_t`` is NaN and ``e``
    falls back to ``d_R`` (``np.fmax``). With ``return_components`` returns ``(e, d_R, d_t)``.
    """
    T1 = _as_f64("T1", T1, (4, 4))
    T2 = _as_f64("T2", T2, (4, 4))
    dR = rotation_error_deg(T1, T2)
    dt = translation_angle_deg(T1[..., :3, 3], T2[..., :3, 3])
    e = np.fmax(dR, dt)
    return (e, dR, dt) if return_components else e


# --------------------------------------------------------------------------- SO(3) parametrisations
def skew(w: np.ndarray) -> np.ndarray:
    """Cross-product matrix ``[w]_x`` of ``(*, 3)`` vectors -> ``(*, 3, 3)``."""
    w = _as_f64("w", w, (3,))
    O = np.zeros(w.shape[:-1])
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    return np.stack([np.stack([O, -z, y], -1), np.stack([z, O, -x], -1), np.stack([-y, x, O], -1)], -2)


def so3_exp(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: rotation vector ``(*, 3)`` in **radians** -> ``(*, 3, 3)``."""
    w = _as_f64("rotvec", rotvec, (3,))
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    Kx = skew(w)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    A = np.where(small, 1.0 - th**2 / 6.0, np.sin(ths) / ths)
    B = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    return np.eye(3) + A * Kx + B * (Kx @ Kx)


def axis_angle_to_matrix(axis: np.ndarray, angle_deg: np.ndarray) -> np.ndarray:
    """Rotation about ``axis`` ``(*, 3)`` (normalised here) by ``angle_deg`` ``(*)`` degrees."""
    axis = _as_f64("axis", axis, (3,))
    n = np.linalg.norm(axis, axis=-1, keepdims=True)
    if np.any(n <= 0):
        raise ValueError("axis: zero-length rotation axis")
    ang = np.radians(np.asarray(angle_deg, dtype=np.float64))[..., None]
    return so3_exp(axis / n * ang)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`so3_exp`: rotations ``(*, 3, 3)`` -> rotation vectors ``(*, 3)`` in **radians**
    (angle in [0, pi]; via :func:`matrix_to_axis_angle`)."""
    axis, angle = matrix_to_axis_angle(R)
    return axis * np.radians(angle)[..., None]


def matrix_to_axis_angle(R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit axis ``(*, 3)`` and angle in [0, 180] degrees ``(*)`` of rotations ``(*, 3, 3)``.

    Uses the quaternion (robust at 180 degrees); the axis is arbitrary ((1, 0, 0)) at angle 0.
    """
    q = matrix_to_quat(R)
    v = q[..., :3]
    s = np.linalg.norm(v, axis=-1)
    ang = np.degrees(2.0 * np.arctan2(s, q[..., 3]))
    axis = np.where(s[..., None] > 1e-15, v / np.where(s > 1e-15, s, 1.0)[..., None], np.array([1.0, 0, 0]))
    return axis, ang


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternions ``(*, 4)`` in ``(x, y, z, w)`` order (normalised here) -> ``(*, 3, 3)``."""
    q = _as_f64("q", q, (4,))
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(~np.isfinite(n)) or np.any(n <= 0):
        raise ValueError("q: quaternions must be finite and non-zero")
    x, y, z, w = np.moveaxis(q / n, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotations ``(*, 3, 3)`` (or poses) -> unit quaternions ``(*, 4)`` ``(x, y, z, w)``, ``w >= 0``.

    Shepperd's method (J. Guidance 1978): the largest of the four squared components is
    recovered from the diagonal, the others from off-diagonal sums, so it is stable everywhere.
    """
    M = _rot("R", R)
    m00, m11, m22 = M[..., 0, 0], M[..., 1, 1], M[..., 2, 2]
    tr = m00 + m11 + m22
    # 4 * squared components (w, x, y, z)
    cand = np.stack([1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    k = np.argmax(cand, axis=-1)
    r = np.sqrt(np.maximum(np.take_along_axis(cand, k[..., None], -1)[..., 0], 1e-300))  # = 2|comp|
    d21, d02, d10 = M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]
    s01, s02, s12 = M[..., 0, 1] + M[..., 1, 0], M[..., 0, 2] + M[..., 2, 0], M[..., 1, 2] + M[..., 2, 1]
    # each row: (x, y, z, w) * 2r  for the chosen pivot
    q_w = np.stack([d21, d02, d10, r * r], -1)
    q_x = np.stack([r * r, s01, s02, d21], -1)
    q_y = np.stack([s01, r * r, s12, d02], -1)
    q_z = np.stack([s02, s12, r * r, d10], -1)
    allq = np.stack([q_w, q_x, q_y, q_z], -2)  # (*, 4 pivots, 4)
    q = np.take_along_axis(allq, k[..., None, None], -2)[..., 0, :] / (2.0 * r[..., None])
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Nearest rotation (Frobenius) to ``(*, 3, 3)`` matrices via SVD, ``det = +1`` enforced."""
    M = _as_f64("M", M, (3, 3))
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    D = np.zeros(M.shape)
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = d
    return U @ D @ Vt


# --------------------------------------------------------------------------- (un)projection
def pixel_grid(H: int, W: int, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of a fixed sampling grid on an ``H x W`` image (deterministic).

    The grid has spacing ``stride`` and is centred: it starts at ``((H - 1) % stride) // 2``
    (rows) and ``((W - 1) % stride) // 2`` (cols), so it is symmetric about the image centre
    when possible. Returns 1-D int64 arrays ``rows (h,)``, ``cols (w,)``.
    """
    if int(stride) != stride or stride < 1:
        raise ValueError(f"stride: expected a positive integer, got {stride!r}")
    if H < 1 or W < 1:
        raise ValueError(f"H, W: expected positive sizes, got {H}x{W}")
    stride = int(stride)
    r0 = ((H - 1) % stride) // 2
    c0 = ((W - 1) % stride) // 2
    return np.arange(r0, H, stride, dtype=np.int64), np.arange(c0, W, stride, dtype=np.int64)


def unproject_depth(
    depth: np.ndarray, K: np.ndarray, T_cw: np.ndarray | None = None, stride: int = 1
) -> np.ndarray:
    """Back-project z-depth maps to 3-D points.

    Args:
        depth: ``(*, H, W)`` z-depth along the optical axis.
        K: ``(*, 3, 3)`` intrinsics in pixels of the depth grid.
        T_cw: optional camera-from-world extrinsics ``(*, 4, 4)``; points are returned in world
            coordinates if given, else in camera coordinates.
        stride: sample the :func:`pixel_grid` with this stride (1 = every pixel).

    Returns:
        ``(*, h, w, 3)`` points, ``X_cam = d * K^-1 [u, v, 1]^T`` with ``(u, v) = (col, row)``,
        ``X_world = R^T (X_cam - t)``. Invalid depth values propagate unchanged.
    """
    D = np.asarray(depth, dtype=np.float64)
    if D.ndim < 2:
        raise ValueError(f"depth: expected shape (*, H, W), got {tuple(D.shape)}")
    K = _as_f64("K", K, (3, 3))
    rows, cols = pixel_grid(D.shape[-2], D.shape[-1], stride)
    D = D[..., rows[:, None], cols[None, :]]
    fx, fy = K[..., 0, 0], K[..., 1, 1]
    cx, cy, sk = K[..., 0, 2], K[..., 1, 2], K[..., 0, 1]
    e = (...,) + (None, None)
    y = (rows[:, None] - cy[e]) / fy[e]
    x = (cols[None, :] - cx[e] - sk[e] * y) / fx[e]
    y = np.broadcast_to(y, D.shape)
    x = np.broadcast_to(x, D.shape)
    Xc = np.stack([x * D, y * D, D], axis=-1)
    if T_cw is None:
        return Xc
    T = _as_f64("T_cw", T_cw, (4, 4))
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    e2 = (...,) + (None, None)
    return np.einsum("...ji,...hwj->...hwi", R, Xc - t[e2 + (slice(None),)])


def project_points(X: np.ndarray, K: np.ndarray, T_cw: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Project points ``(*, N, 3)`` (world if ``T_cw`` ``(*, 4, 4)`` is given, else camera).

    Returns ``uv (*, N, 2)`` pixel coordinates and ``z (*, N)`` depths; ``uv`` is NaN where
    ``z <= 0`` (behind the camera).
    """
    X = _as_f64("X", X, (3,))
    K = _as_f64("K", K, (3, 3))
    Xc = X if T_cw is None else transform_points(T_cw, X)
    z = Xc[..., 2]
    zs = np.where(z > 0, z, np.nan)
    p = np.einsum("...ij,...nj->...ni", K, Xc)
    uv = p[..., :2] / zs[..., None]
    return uv, z


def reprojection_errors(X: np.ndarray, uv: np.ndarray, T_cw: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel reprojection errors and depths of world points in several views.

    Args:
        X: ``(N, 3)`` world points; uv: ``(N, S, 2)`` observed pixels (OpenCV convention);
        T_cw: ``(S, 4, 4)`` camera-from-world; K: ``(S, 3, 3)``.

    Returns:
        ``err (N, S)``: ``|| pi(K (R X + t)) - uv ||`` in pixels, ``inf`` where not finite (a NaN
        observation, a point at infinity); ``z (N, S)``: camera depths, ``-1`` where not finite.
        Points behind a camera keep their (meaningless) error: callers gate on ``z > 0``.
    """
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        Xc = np.einsum("sij,nj->nsi", T_cw[:, :3, :3], X) + T_cw[None, :, :3, 3]
        z = Xc[..., 2]
        p = np.einsum("sij,nsj->nsi", K, Xc)
        proj = p[..., :2] / z[..., None]
        err = np.linalg.norm(proj - uv, axis=-1)
    err = np.where(np.isfinite(err), err, np.inf)
    z = np.where(np.isfinite(z), z, -1.0)
    return err, z
