"""Poses: ``geometry_msgs/Pose`` / ``Transform`` <-> 4x4 float64 rigid transforms."""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from geometry_msgs.msg import Point, Pose, Quaternion, Transform, Vector3

from geocond_core.geometry import matrix_to_quat, quat_to_matrix

from geocond_core.checks import HOMOGENEOUS_TOL, orthonormality
from geocond_ros.conversions._base import QUAT_NORM_TOL, ROTATION_TOL, MessageError


# --------------------------------------------------------------------------- poses
def _quat(name: str, q: Any) -> np.ndarray:
    v = np.array([float(q.x), float(q.y), float(q.z), float(q.w)])
    if not np.isfinite(v).all():
        raise MessageError(f"{name}: non-finite quaternion {v.tolist()}")
    with np.errstate(over="ignore"):  # a huge component: norm inf, refused below
        # the row-wise reduction of poses_to_matrices, so both agree bit for bit (a 1-D norm is a
        # BLAS dot product whose rounding depends on the CPU)
        n = float(np.linalg.norm(v[None], axis=1)[0])
    if abs(n - 1.0) > QUAT_NORM_TOL:
        raise MessageError(f"{name}: quaternion norm {n:.6g} is not 1 (tolerance {QUAT_NORM_TOL:g})")
    return v / n


def _vec(name: str, p: Any) -> np.ndarray:
    v = np.array([float(p.x), float(p.y), float(p.z)])
    if not np.isfinite(v).all():
        raise MessageError(f"{name}: non-finite vector {v.tolist()}")
    return v


def _rt(name: str, T: Any) -> tuple[np.ndarray, np.ndarray]:
    """Validated rotation and translation of a ``(4, 4)`` / ``(3, 4)`` rigid transform."""
    M = np.asarray(T, dtype=np.float64)
    if M.shape not in ((4, 4), (3, 4)):
        raise MessageError(f"{name}: expected shape (4, 4) or (3, 4), got {tuple(M.shape)}")
    if not np.isfinite(M).all():
        raise MessageError(f"{name}: non-finite values")
    if M.shape == (4, 4) and np.abs(M[3] - (0.0, 0.0, 0.0, 1.0)).max() > HOMOGENEOUS_TOL:
        raise MessageError(f"{name}: last row must be (0, 0, 0, 1), got {M[3].tolist()}")
    R = M[:3, :3]
    orth = float(orthonormality(R)[0])  # huge entries: inf / nan, refused below
    if not orth <= ROTATION_TOL:
        raise MessageError(f"{name}: rotation not orthonormal (||R^T R - I||_F = {orth:.3g} > {ROTATION_TOL:g})")
    if np.linalg.det(R) <= 0:
        raise MessageError(f"{name}: rotation is a reflection (det <= 0)")
    return R, M[:3, 3]


def _se3(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def pose_to_matrix(pose: Any, *, name: str = "Pose") -> np.ndarray:
    """``geometry_msgs/Pose`` -> ``(4, 4)`` float64 (the transform the pose encodes)."""
    q = _quat(f"{name}.orientation", pose.orientation)
    return _se3(quat_to_matrix(q), _vec(f"{name}.position", pose.position))


def matrix_to_pose(T: Any, *, name: str = "T") -> Pose:
    """``(4, 4)`` or ``(3, 4)`` rigid transform -> ``geometry_msgs/Pose`` (quaternion ``w >= 0``)."""
    R, t = _rt(name, T)
    x, y, z, w = matrix_to_quat(R).tolist()
    return Pose(position=Point(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                orientation=Quaternion(x=x, y=y, z=z, w=w))


def transform_to_matrix(tf: Any, *, name: str = "Transform") -> np.ndarray:
    """``geometry_msgs/Transform`` -> ``(4, 4)`` float64."""
    q = _quat(f"{name}.rotation", tf.rotation)
    return _se3(quat_to_matrix(q), _vec(f"{name}.translation", tf.translation))


def matrix_to_transform(T: Any, *, name: str = "T") -> Transform:
    """``(4, 4)`` or ``(3, 4)`` rigid transform -> ``geometry_msgs/Transform``."""
    R, t = _rt(name, T)
    x, y, z, w = matrix_to_quat(R).tolist()
    return Transform(translation=Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                     rotation=Quaternion(x=x, y=y, z=z, w=w))


def poses_to_matrices(poses: Sequence[Any], *, name: str = "poses") -> np.ndarray:
    """Sequence of N ``geometry_msgs/Pose`` -> ``(N, 4, 4)`` float64 (vectorised)."""
    n = len(poses)
    qp = np.empty((n, 7))
    for k, p in enumerate(poses):
        o, t = p.orientation, p.position
        qp[k] = (o.x, o.y, o.z, o.w, t.x, t.y, t.z)
    return pose_rows_to_matrices(qp, name=name)


def pose_rows_to_matrices(qp: np.ndarray, *, name: str = "poses") -> np.ndarray:
    """``(N, 7)`` rows ``(qx, qy, qz, qw, x, y, z)``, the fields of N ``geometry_msgs/Pose``, -> ``(N, 4, 4)``
    float64: the arithmetic of :func:`poses_to_matrices` (which reads the fields into such rows)."""
    n = qp.shape[0]
    bad = ~np.isfinite(qp).all(axis=1)
    if bad.any():
        raise MessageError(f"{name}[{int(np.argmax(bad))}]: non-finite pose {qp[int(np.argmax(bad))].tolist()}")
    with np.errstate(over="ignore"):  # a huge component: norm inf, refused below
        norm = np.linalg.norm(qp[:, :4], axis=1)
    off = np.abs(norm - 1.0) > QUAT_NORM_TOL
    if off.any():
        k = int(np.argmax(off))
        raise MessageError(f"{name}[{k}].orientation: quaternion norm {norm[k]:.6g} is not 1 "
                           f"(tolerance {QUAT_NORM_TOL:g})")
    T = np.zeros((n, 4, 4))
    if n:
        T[:, :3, :3] = quat_to_matrix(qp[:, :4] / norm[:, None])  # as pose_to_matrix, bit for bit
    T[:, :3, 3] = qp[:, 4:]
    T[:, 3, 3] = 1.0
    return T


def matrices_to_poses(T: Any, *, name: str = "T") -> list[Pose]:
    """``(N, 4, 4)`` or ``(N, 3, 4)`` rigid transforms -> list of ``geometry_msgs/Pose``."""
    M = np.asarray(T, dtype=np.float64)
    if M.ndim != 3 or M.shape[1:] not in ((4, 4), (3, 4)):
        raise MessageError(f"{name}: expected shape (N, 4, 4) or (N, 3, 4), got {tuple(M.shape)}")
    for k in range(M.shape[0]):
        _rt(f"{name}[{k}]", M[k])
    q = matrix_to_quat(M[:, :3, :3]) if M.shape[0] else np.zeros((0, 4))
    t = M[:, :3, 3]
    return [Pose(position=Point(x=float(t[k, 0]), y=float(t[k, 1]), z=float(t[k, 2])),
                 orientation=Quaternion(x=float(q[k, 0]), y=float(q[k, 1]), z=float(q[k, 2]), w=float(q[k, 3])))
            for k in range(M.shape[0])]
