"""Message <-> core translation: ``sensor_msgs`` / ``geometry_msgs`` / ``msg_defs`` <-> numpy.

Pure functions, no node code. Readers accept rclpy messages *and* rosbags-deserialised
messages (duck typing: array fields may be ``array.array``, ``bytes``, lists or numpy arrays),
so the live nodes and the offline evaluator share one translation. Writers build rclpy
messages.

Conventions (binding, see ``geocond_core``):

* images in the core are ``(H, W, 3)`` uint8 **RGB** (``rgb8``, ``bgr8``, ``rgba8``, ``bgra8``,
  ``mono8`` are read; ``mono8`` is replicated to 3 channels) or ``(H, W)`` float32 (``32FC1``);
* poses are 4x4 float64 camera-from-world (OpenCV axes); ROS quaternions are ``(x, y, z, w)``;
* intrinsics are 3x3 pinhole in pixels; ``BackboneOutput.intrinsics`` is row-major ``9 * S``.

Tolerances: a quaternion is accepted when ``| ||q|| - 1 | <= QUAT_NORM_TOL`` (1e-3; it is
then normalised), a rotation block when ``||R^T R - I||_F <= ROTATION_TOL`` (1e-4, as
:data:`geocond_core.prediction.ROTATION_TOL`) and ``det R > 0``. Image sides are limited to
``MAX_IMAGE_DIM`` (8192) pixels.

Every validation error is a :class:`MessageError` (a ``ValueError``) whose message starts with
the offending field's path, e.g. ``"BackboneOutput.depth[2]: 32FC1 image 10x12 does not match
depth[0] 392x518"``.
"""

from __future__ import annotations

import array
import math
from typing import Any, Sequence

import numpy as np

from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Pose, Quaternion, Transform, Vector3
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header

from geocond_core.geometry import matrix_to_quat, quat_to_matrix
from geocond_core.prediction import Prediction, PredictionError, certify_depth

__all__ = [
    "EDGE_DECISIONS",
    "edge_frame_ids",
    "MessageError",
    "QUAT_NORM_TOL",
    "ROTATION_TOL",
    "MAX_IMAGE_DIM",
    "COLOR_ENCODINGS",
    "stamp_to_ns",
    "ns_to_stamp",
    "make_header",
    "image_to_array",
    "array_to_image",
    "camera_info_to_K",
    "K_to_camera_info",
    "pose_to_matrix",
    "matrix_to_pose",
    "transform_to_matrix",
    "matrix_to_transform",
    "poses_to_matrices",
    "matrices_to_poses",
    "image_batch_to_arrays",
    "make_image_batch",
    "prediction_to_backbone_output",
    "backbone_output_to_prediction",
    "covariance_from_uncertainty",
]

QUAT_NORM_TOL: float = 1e-3
"""Maximum ``| ||q|| - 1 |`` of a message quaternion (it is normalised once accepted)."""
ROTATION_TOL: float = 1e-4
"""Maximum ``||R^T R - I||_F`` of a rotation block written into a message."""
MAX_IMAGE_DIM: int = 8192
"""Largest accepted image width or height in pixels (guards against absurd allocations)."""

#: encoding -> (bytes per pixel, channel order of the stored bytes); ``32FC1`` is float.
_ENCODINGS: dict[str, int] = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "32FC1": 4}
COLOR_ENCODINGS: tuple[str, ...] = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")
"""Encodings read as ``(H, W, 3)`` uint8 RGB."""
_WRITABLE: tuple[str, ...] = ("rgb8", "bgr8", "mono8", "32FC1")
_INT32_MAX = 2**31 - 1
_INT64_MAX = 2**63 - 1


class MessageError(ValueError):
    """A message failed validation; ``str(err)`` starts with the field path (e.g. ``Image.step``)."""


# --------------------------------------------------------------------------- helpers
def _u8(buf: Any) -> np.ndarray:
    """Zero-copy uint8 view of an ``array.array`` / bytes / numpy / list field."""
    if isinstance(buf, np.ndarray):
        return buf.reshape(-1).view(np.uint8) if buf.dtype.itemsize == 1 else np.frombuffer(buf.tobytes(), np.uint8)
    if isinstance(buf, (bytes, bytearray, memoryview, array.array)):
        return np.frombuffer(buf, dtype=np.uint8)
    return np.asarray(buf, dtype=np.uint8).reshape(-1)


def _u8_array(view: memoryview | bytes) -> array.array:
    """``array.array('B')`` from a buffer in one copy (rclpy's setters accept it as is)."""
    out = array.array("B")
    out.frombytes(view)
    return out


def _finite_f64(name: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise MessageError(f"{name}: cannot convert to float64 ({exc})") from exc
    if arr.shape != shape:
        raise MessageError(f"{name}: expected shape {shape}, got {tuple(arr.shape)}")
    if not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0].tolist()
        raise MessageError(f"{name}: non-finite value at index {bad}")
    return arr


def _int_id(name: str, value: Any) -> int:
    v = int(value)
    if v < 0 or v > _INT64_MAX:
        raise MessageError(f"{name}: {v} outside the int64 range of core frame ids")
    return v


# --------------------------------------------------------------------------- time
def stamp_to_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time`` (``sec``, ``nanosec``) -> integer nanoseconds."""
    sec, nsec = int(stamp.sec), int(stamp.nanosec)
    if not 0 <= nsec < 1_000_000_000:
        raise MessageError(f"Time.nanosec: {nsec} outside [0, 1e9)")
    return sec * 1_000_000_000 + nsec


def ns_to_stamp(ns: int) -> Time:
    """Integer nanoseconds -> ``builtin_interfaces/Time`` (``sec`` floors, ``nanosec`` in [0, 1e9))."""
    ns = int(ns)
    sec, nsec = divmod(ns, 1_000_000_000)
    if not -(2**31) <= sec <= _INT32_MAX:
        raise MessageError(f"Time.sec: {ns} ns does not fit the int32 seconds of builtin_interfaces/Time")
    return Time(sec=sec, nanosec=nsec)


def make_header(stamp: Any = None, frame_id: str = "") -> Header:
    """``std_msgs/Header`` from a stamp (``Time``, integer ns or ``None`` = 0) and a frame id."""
    if stamp is None:
        t = Time()
    elif isinstance(stamp, (int, np.integer)):
        t = ns_to_stamp(int(stamp))
    else:
        t = Time(sec=int(stamp.sec), nanosec=int(stamp.nanosec))
    return Header(stamp=t, frame_id=str(frame_id))


def _copy_header(header: Any) -> Header:
    if header is None:
        return Header()
    if isinstance(header, Header):
        return Header(stamp=Time(sec=header.stamp.sec, nanosec=header.stamp.nanosec), frame_id=header.frame_id)
    return make_header(header.stamp, header.frame_id)


# --------------------------------------------------------------------------- images
def _check_image(msg: Any, name: str) -> tuple[str, int, int, int, int]:
    """Validate the geometry fields; returns (encoding, height, width, step, bytes/pixel)."""
    enc = str(msg.encoding)
    if enc not in _ENCODINGS:
        raise MessageError(f"{name}.encoding: unknown encoding {enc!r} (supported: {', '.join(_ENCODINGS)})")
    H, W, step = int(msg.height), int(msg.width), int(msg.step)
    for field, v in (("height", H), ("width", W)):
        if v <= 0:
            raise MessageError(f"{name}.{field}: empty image ({W}x{H}, width x height)")
        if v > MAX_IMAGE_DIM:
            raise MessageError(f"{name}.{field}: {v} exceeds the maximum image side {MAX_IMAGE_DIM}")
    bpp = _ENCODINGS[enc]
    if step < W * bpp:
        raise MessageError(f"{name}.step: {step} is smaller than width * bytes per pixel = {W} * {bpp} = {W * bpp} "
                           f"for {enc}")
    n = len(msg.data)
    if n != H * step:
        raise MessageError(f"{name}.data: {n} bytes, expected height * step = {H} * {step} = {H * step}")
    return enc, H, W, step, bpp


def _image_view(msg: Any, name: str, allow_nonfinite: bool) -> np.ndarray:
    """Like :func:`image_to_array` but may return a view of the message buffer."""
    enc, H, W, step, bpp = _check_image(msg, name)
    raw = _u8(msg.data).reshape(H, step)[:, : W * bpp]
    if enc == "32FC1":
        dt = np.dtype(">f4" if int(msg.is_bigendian) else "<f4")
        out = np.ascontiguousarray(raw).view(dt).reshape(H, W)
        if dt.byteorder == ">":
            out = out.astype(np.float32)
        if not allow_nonfinite:
            bad = ~np.isfinite(out)
            if bad.any():
                r, c = np.argwhere(bad)[0].tolist()
                raise MessageError(f"{name}.data: {int(bad.sum())} non-finite 32FC1 values (first at row {r}, col {c})")
        return out
    px = raw.reshape(H, W, bpp)
    if enc == "mono8":
        return np.repeat(px, 3, axis=2)
    if enc in ("rgb8", "rgba8"):
        return px[:, :, :3]
    return px[:, :, 2::-1]  # bgr8 / bgra8 -> RGB


def image_to_array(msg: Any, *, name: str = "Image", allow_nonfinite: bool = False) -> np.ndarray:
    """``sensor_msgs/Image`` -> owned numpy array.

    Colour encodings (``rgb8``, ``bgr8``, ``rgba8``, ``bgra8``, ``mono8``) give ``(H, W, 3)``
    uint8 RGB (alpha dropped, mono replicated); ``32FC1`` gives ``(H, W)`` float32 (big-endian
    data byte-swapped). Row padding (``step > width * bpp``) is allowed. Non-finite ``32FC1``
    values are rejected unless ``allow_nonfinite``.

    Raises:
        MessageError: unknown encoding, empty or huge (> ``MAX_IMAGE_DIM``) sides,
            ``step < width * bpp``, ``len(data) != height * step``, non-finite floats; the
            message names ``{name}.<field>`` and the offending value.
    """
    out = _image_view(msg, name, allow_nonfinite)
    return np.array(out, copy=True, order="C")


def array_to_image(arr: Any, encoding: str = "rgb8", header: Any = None, *, name: str = "image",
                   allow_nonfinite: bool = False) -> Image:
    """numpy array -> ``sensor_msgs/Image`` (no row padding, little-endian).

    ``arr`` follows the core's convention: ``(H, W, 3)`` uint8 RGB for ``rgb8`` / ``bgr8`` (the
    channels are reversed for ``bgr8``); ``(H, W)`` uint8 or ``(H, W, 3)`` uint8 with equal
    channels for ``mono8``; ``(H, W)`` real for ``32FC1`` (cast to float32, finite unless
    ``allow_nonfinite``).
    """
    if encoding not in _WRITABLE:
        raise MessageError(f"{name}: cannot write encoding {encoding!r} (writable: {', '.join(_WRITABLE)})")
    a = np.asarray(arr)
    if encoding == "32FC1":
        if a.ndim != 2:
            raise MessageError(f"{name}: 32FC1 needs shape (H, W), got {tuple(a.shape)}")
        if a.dtype.kind not in "fiu":
            raise MessageError(f"{name}: 32FC1 needs real values, got dtype {a.dtype}")
        a = np.ascontiguousarray(a, dtype="<f4")
        if not allow_nonfinite and not np.isfinite(a).all():
            r, c = np.argwhere(~np.isfinite(a))[0].tolist()
            raise MessageError(f"{name}: non-finite 32FC1 value at row {r}, col {c}")
        bpp = 4
    else:
        if a.dtype != np.uint8:
            raise MessageError(f"{name}: {encoding} needs dtype uint8, got {a.dtype}")
        if encoding == "mono8":
            if a.ndim == 3 and a.shape[2] == 3:
                if not ((a[..., 0] == a[..., 1]).all() and (a[..., 0] == a[..., 2]).all()):
                    raise MessageError(f"{name}: mono8 from (H, W, 3) needs equal channels (pass (H, W) gray)")
                a = a[..., 0]
            if a.ndim != 2:
                raise MessageError(f"{name}: mono8 needs shape (H, W), got {tuple(a.shape)}")
            bpp = 1
        else:
            if a.ndim != 3 or a.shape[2] != 3:
                raise MessageError(f"{name}: {encoding} needs shape (H, W, 3) RGB, got {tuple(a.shape)}")
            if encoding == "bgr8":
                a = a[:, :, ::-1]
            bpp = 3
        a = np.ascontiguousarray(a)
    H, W = int(a.shape[0]), int(a.shape[1])
    if not (0 < H <= MAX_IMAGE_DIM and 0 < W <= MAX_IMAGE_DIM):
        raise MessageError(f"{name}: image size {W}x{H} (width x height) outside 1..{MAX_IMAGE_DIM}")
    msg = Image(header=_copy_header(header), height=H, width=W, encoding=encoding, is_bigendian=0, step=W * bpp)
    msg.data = _u8_array(memoryview(a).cast("B"))
    return msg


# --------------------------------------------------------------------------- intrinsics
def camera_info_to_K(msg: Any, *, name: str = "CameraInfo") -> np.ndarray:
    """``sensor_msgs/CameraInfo.k`` -> ``(3, 3)`` float64 pinhole (distortion is ignored).

    Raises :class:`MessageError` for an all-zero ``k`` (uncalibrated camera), non-finite values,
    a last row other than ``(0, 0, 1)`` or non-positive focal lengths.
    """
    K = _finite_f64(f"{name}.k", np.asarray(msg.k, dtype=np.float64).reshape(-1), (9,)).reshape(3, 3)
    if not K.any():
        raise MessageError(f"{name}.k: all zeros (uncalibrated camera)")
    if np.abs(K[2] - (0.0, 0.0, 1.0)).max() > 1e-9:
        raise MessageError(f"{name}.k: last row must be (0, 0, 1), got {K[2].tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise MessageError(f"{name}.k: focal lengths must be > 0, got fx={K[0, 0]:g}, fy={K[1, 1]:g}")
    return K


def K_to_camera_info(K: Any, width: int, height: int, header: Any = None, *, name: str = "K") -> CameraInfo:
    """``(3, 3)`` pinhole -> rectified ``sensor_msgs/CameraInfo`` (plumb_bob, zero distortion,
    ``R = I``, ``P = [K | 0]``)."""
    Km = _finite_f64(name, K, (3, 3))
    if np.abs(Km[2] - (0.0, 0.0, 1.0)).max() > 1e-9 or Km[0, 0] <= 0 or Km[1, 1] <= 0:
        raise MessageError(f"{name}: not a pinhole matrix (last row (0, 0, 1), fx, fy > 0): {Km.tolist()}")
    W, H = int(width), int(height)
    if not (0 < W <= MAX_IMAGE_DIM and 0 < H <= MAX_IMAGE_DIM):
        raise MessageError(f"{name}: image size {W}x{H} (width x height) outside 1..{MAX_IMAGE_DIM}")
    P = np.zeros((3, 4))
    P[:, :3] = Km
    return CameraInfo(header=_copy_header(header), height=H, width=W, distortion_model="plumb_bob",
                      d=[0.0] * 5, k=Km.reshape(-1), r=np.eye(3).reshape(-1), p=P.reshape(-1))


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
    if M.shape == (4, 4) and np.abs(M[3] - (0.0, 0.0, 0.0, 1.0)).max() > 1e-6:
        raise MessageError(f"{name}: last row must be (0, 0, 0, 1), got {M[3].tolist()}")
    R = M[:3, :3]
    with np.errstate(over="ignore", invalid="ignore"):  # huge entries: inf / nan, refused below
        orth = float(np.linalg.norm(R.T @ R - np.eye(3)))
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


# --------------------------------------------------------------------------- ImageBatch
def _frame_ids(name: str, ids: Any) -> np.ndarray:
    vals = [_int_id(f"{name}[{k}]", v) for k, v in enumerate(ids)]
    fid = np.asarray(vals, dtype=np.int64).reshape(-1)
    uniq, counts = np.unique(fid, return_counts=True)
    if (counts > 1).any():
        dup = int(uniq[np.argmax(counts > 1)])
        raise MessageError(f"{name}: duplicated frame id {dup} at positions {np.flatnonzero(fid == dup).tolist()}")
    return fid


def image_batch_to_arrays(msg: Any, *, name: str = "ImageBatch"
                          ) -> tuple[np.ndarray, list[np.ndarray], np.ndarray | None]:
    """``msg_defs/ImageBatch`` -> ``(frame_ids (S,) int64, [S x (H, W, 3) uint8 RGB], K (S, 3, 3) or None)``.

    Checks: ``S >= 2``; ``len(images) == len(frame_ids)``; ``camera_info`` empty or of length S
    (with sizes, when set, equal to the image's); unique frame ids; colour encodings only; all
    images of one size.
    """
    fid = _frame_ids(f"{name}.frame_ids", msg.frame_ids)
    S = int(fid.shape[0])
    if S < 2:
        raise MessageError(f"{name}.frame_ids: a batch needs S >= 2 frames, got {S}")
    if len(msg.images) != S:
        raise MessageError(f"{name}.images: {len(msg.images)} images for {S} frame_ids")
    images = []
    for k, im in enumerate(msg.images):
        field = f"{name}.images[{k}]"
        if str(im.encoding) not in COLOR_ENCODINGS:
            raise MessageError(f"{field}.encoding: {im.encoding!r} is not a colour encoding "
                               f"({', '.join(COLOR_ENCODINGS)})")
        a = image_to_array(im, name=field)
        if k and a.shape != images[0].shape:
            raise MessageError(f"{field}: image {a.shape[1]}x{a.shape[0]} does not match images[0] "
                               f"{images[0].shape[1]}x{images[0].shape[0]} (width x height)")
        images.append(a)
    K = None
    nci = len(msg.camera_info)
    if nci not in (0, S):
        raise MessageError(f"{name}.camera_info: length {nci}, expected 0 or S = {S}")
    if nci:
        H, W = images[0].shape[:2]
        Ks = []
        for k, ci in enumerate(msg.camera_info):
            field = f"{name}.camera_info[{k}]"
            if (int(ci.width), int(ci.height)) not in ((0, 0), (W, H)):
                raise MessageError(f"{field}: size {ci.width}x{ci.height} does not match images[{k}] {W}x{H}")
            Ks.append(camera_info_to_K(ci, name=field))
        K = np.stack(Ks)
    return fid, images, K


def make_image_batch(batch_id: int, frame_ids: Sequence[int], images: Sequence[Any], K: Any = None,
                     stamp: Any = None, *, encoding: str = "rgb8", frame_id: str = "") -> Any:
    """Build an ``msg_defs/ImageBatch`` from RGB ``(H, W, 3)`` uint8 images (``encoding`` as stored).

    ``K`` is ``None`` (unknown intrinsics: empty ``camera_info``), one ``(3, 3)`` shared by all
    frames, or ``(S, 3, 3)``. ``stamp``: ``Time``, integer ns or ``None``. The result passes
    :func:`image_batch_to_arrays`.
    """
    from msg_defs.msg import ImageBatch

    if encoding not in COLOR_ENCODINGS or encoding not in _WRITABLE:
        raise MessageError(f"ImageBatch.images: encoding {encoding!r} not one of rgb8, bgr8, mono8")
    bid = int(batch_id)
    if not 0 <= bid < 2**64:
        raise MessageError(f"ImageBatch.batch_id: {bid} outside uint64")
    fid = _frame_ids("ImageBatch.frame_ids", frame_ids)
    S = int(fid.shape[0])
    if S < 2:
        raise MessageError(f"ImageBatch.frame_ids: a batch needs S >= 2 frames, got {S}")
    if len(images) != S:
        raise MessageError(f"ImageBatch.images: {len(images)} images for {S} frame_ids")
    header = make_header(stamp, frame_id)
    msgs = []
    for k, im in enumerate(images):
        m = array_to_image(im, encoding, header, name=f"ImageBatch.images[{k}]")
        if k and (m.height, m.width) != (msgs[0].height, msgs[0].width):
            raise MessageError(f"ImageBatch.images[{k}]: image {m.width}x{m.height} does not match images[0] "
                               f"{msgs[0].width}x{msgs[0].height}")
        msgs.append(m)
    infos = []
    if K is not None:
        Ka = np.asarray(K, dtype=np.float64)
        if Ka.shape == (3, 3):
            Ka = np.broadcast_to(Ka, (S, 3, 3))
        if Ka.shape != (S, 3, 3):
            raise MessageError(f"ImageBatch.camera_info: K must be (3, 3) or ({S}, 3, 3), got {tuple(Ka.shape)}")
        infos = [K_to_camera_info(Ka[k], msgs[0].width, msgs[0].height, header, name=f"ImageBatch.camera_info[{k}]")
                 for k in range(S)]
    out = ImageBatch(header=header, batch_id=bid, images=msgs, camera_info=infos)
    out.frame_ids = array.array("Q", fid.tolist())
    return out


# --------------------------------------------------------------------------- BackboneOutput
def prediction_to_backbone_output(pred: Prediction, batch_id: int, header: Any = None,
                                  inference_time: float = 0.0, *, backbone_version: str = "") -> Any:
    """``Prediction`` -> ``msg_defs/BackboneOutput``.

    ``backbone_name = pred.backbone``; depth is written as 32FC1 with 0 where ``~valid`` (the
    message's convention), confidence as 32FC1 unchanged; ``pair_stats["inlier_ratio"]`` (if
    present) becomes the row-major float32 ``inlier_ratio`` (NaN kept); other pair stats and
    tokens have no field and are not transmitted. Each depth/confidence image gets ``header``.
    """
    from msg_defs.msg import BackboneOutput, CameraHeadIteration

    if not isinstance(pred, Prediction):
        raise MessageError(f"pred: expected a Prediction, got {type(pred).__name__}")
    bid = int(batch_id)
    if not 0 <= bid < 2**64:
        raise MessageError(f"BackboneOutput.batch_id: {bid} outside uint64")
    t_inf = float(inference_time)
    if not math.isfinite(t_inf) or t_inf < 0:
        raise MessageError(f"BackboneOutput.inference_time: {t_inf!r} must be finite and >= 0")
    hdr = _copy_header(header)
    S = pred.S
    out = BackboneOutput(header=hdr, batch_id=bid, backbone_name=pred.backbone,
                         backbone_version=str(backbone_version), inference_time=t_inf)
    out.frame_ids = array.array("Q", pred.frame_ids.tolist())
    out.cam_from_world = matrices_to_poses(pred.extrinsics, name="Prediction.extrinsics")
    intr = array.array("d")
    intr.frombytes(np.ascontiguousarray(pred.intrinsics, dtype="<f8").tobytes())
    out.intrinsics = intr
    depth = np.where(pred.valid, pred.depth, np.float32(0.0)).astype(np.float32)
    out.depth = [array_to_image(depth[i], "32FC1", hdr, name=f"Prediction.depth[{i}]") for i in range(S)]
    out.confidence = [array_to_image(pred.confidence[i], "32FC1", hdr, name=f"Prediction.confidence[{i}]")
                      for i in range(S)]
    out.lost = [bool(x) for x in pred.lost]
    out.iterations = [CameraHeadIteration(cam_from_world=matrices_to_poses(pred.iterations[l],
                                                                           name=f"Prediction.iterations[{l}]"))
                      for l in range(pred.L)]
    if "inlier_ratio" in pred.pair_stats:
        ir = array.array("f")
        ir.frombytes(np.ascontiguousarray(pred.pair_stats["inlier_ratio"], dtype="<f4").tobytes())
        out.inlier_ratio = ir
    return out


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def _float_stack(name: str, field: str, imgs: Sequence[Any], S: int, like: np.ndarray | None = None,
                 nonnegative: bool = False, minimum: list[float] | None = None) -> np.ndarray:
    """``S`` ``32FC1`` images ``{name}.{field}[i]`` -> one owned, aligned ``(S, H, W)`` float32 stack.

    Each image's bytes are copied once, straight into the stack (message buffers need not be
    4-byte aligned; big-endian data is swapped in place). With ``nonnegative``, the values must
    be finite and ``>= 0`` (depth: 0 marks invalid): checked by the stack's min and max (NaN
    propagates into both), and only a failure looks for the first offending frame. All images
    must have the size of ``imgs[0]`` (or of ``like``, named ``depth[0]``). With ``nonnegative``
    and a ``minimum`` list, the stack's minimum is appended to it (no second pass for the caller).
    """
    out: np.ndarray | None = None if like is None else np.empty_like(like)
    for i, im in enumerate(imgs):
        f = f"{name}.{field}[{i}]"
        if str(im.encoding) != "32FC1":
            raise MessageError(f"{f}.encoding: {im.encoding!r}, expected 32FC1")
        _, H, W, step, _ = _check_image(im, f)
        if out is None:
            out = np.empty((S, H, W), np.float32)
        elif (H, W) != out.shape[1:]:
            raise MessageError(f"{f}: 32FC1 image {W}x{H} does not match depth[0] {out.shape[2]}x{out.shape[1]}")
        out[i].view(np.uint8).reshape(H, 4 * W)[:] = _u8(im.data).reshape(H, step)[:, : 4 * W]
        if int(im.is_bigendian):
            out[i].byteswap(inplace=True)
    assert out is not None
    if not nonnegative:
        return out
    lo, hi = out.min(), out.max()
    if not (np.isfinite(lo) and np.isfinite(hi)):
        i = int(np.argmax(~np.isfinite(out).all(axis=(1, 2))))
        bad = ~np.isfinite(out[i])
        r, c = np.argwhere(bad)[0].tolist()
        raise MessageError(f"{name}.{field}[{i}].data: {int(bad.sum())} non-finite 32FC1 values "
                           f"(first at row {r}, col {c})")
    if lo < 0:
        i = int(np.argmax(out.min(axis=(1, 2)) < 0))
        raise MessageError(f"{name}.{field}[{i}]: negative {field} {float(out[i].min()):g} (0 marks invalid)")
    if minimum is not None:
        minimum.append(float(lo))
    return out


def backbone_output_to_prediction(msg: Any, *, name: str = "BackboneOutput") -> Prediction:
    """``msg_defs/BackboneOutput`` -> ``Prediction`` (``valid = depth > 0``).

    Inverse of :func:`prediction_to_backbone_output` up to float64 quaternion round-off in the
    poses, float32 in ``inlier_ratio``, and ``backbone = backbone_name`` (or ``"name version"``
    when a version is set). Length checks name the field (``frame_ids`` S, ``cam_from_world``
    S, ``intrinsics`` 9S, ``depth`` / ``confidence`` / ``lost`` S, ``iterations`` L >= 1 of S
    poses, ``inlier_ratio`` 0 or S*S); depth must be finite and >= 0 (confidence finite and in
    [0, 1]: the ``Prediction``'s check, named by frame), all 32FC1 images of one
    size. Remaining :class:`~geocond_core.prediction.PredictionError`s are re-raised as
    :class:`MessageError` prefixed with ``name``.
    """
    fid = _frame_ids(f"{name}.frame_ids", msg.frame_ids)
    S = int(fid.shape[0])
    if S < 2:
        raise MessageError(f"{name}.frame_ids: a batch needs S >= 2 frames, got {S}")

    def need(field: str, n: int, want: int) -> None:
        if n != want:
            raise MessageError(f"{name}.{field}: length {n}, expected {want} (S = {S})")

    need("cam_from_world", len(msg.cam_from_world), S)
    need("intrinsics", len(msg.intrinsics), 9 * S)
    need("depth", len(msg.depth), S)
    need("confidence", len(msg.confidence), S)
    need("lost", len(msg.lost), S)
    if len(msg.iterations) < 1:
        raise MessageError(f"{name}.iterations: empty, expected L >= 1 camera-head iterations")
    for l, it in enumerate(msg.iterations):
        if len(it.cam_from_world) != S:
            raise MessageError(f"{name}.iterations[{l}].cam_from_world: length {len(it.cam_from_world)}, "
                               f"expected S = {S}")
    # every pose of the message in one vectorised pass (the same values as one call per field);
    # a bad pose is then named by the per-field call
    try:
        all_T = poses_to_matrices([*msg.cam_from_world, *(p for it in msg.iterations for p in it.cam_from_world)])
    except MessageError:
        poses_to_matrices(msg.cam_from_world, name=f"{name}.cam_from_world")
        for l, it in enumerate(msg.iterations):
            poses_to_matrices(it.cam_from_world, name=f"{name}.iterations[{l}].cam_from_world")
        raise  # pragma: no cover - the per-field calls raise first
    extr, its = all_T[:S], all_T[S:].reshape(-1, S, 4, 4)
    K = _finite_f64(f"{name}.intrinsics", np.asarray(msg.intrinsics, dtype=np.float64), (9 * S,)).reshape(S, 3, 3)

    depth_min: list[float] = []
    depth = _float_stack(name, "depth", msg.depth, S, nonnegative=True, minimum=depth_min)
    # confidence: finite and in [0, 1] is the Prediction's own check (one min / max pass)
    conf = _float_stack(name, "confidence", msg.confidence, S, like=depth)
    lost = np.array([bool(x) for x in msg.lost], dtype=bool)
    pair_stats = {}
    n_ir = len(msg.inlier_ratio)
    if n_ir not in (0, S * S):
        raise MessageError(f"{name}.inlier_ratio: length {n_ir}, expected 0 or S*S = {S * S}")
    if n_ir:
        ir = np.asarray(msg.inlier_ratio, dtype=np.float32).astype(np.float64).reshape(S, S)
        if np.isinf(ir).any():
            raise MessageError(f"{name}.inlier_ratio: infinite values (NaN marks 'not available')")
        pair_stats["inlier_ratio"] = ir
    backbone = str(msg.backbone_name) or "unknown"
    if str(msg.backbone_version):
        backbone = f"{backbone} {msg.backbone_version}"
    try:
        # the fresh stacks are frozen and handed over without a copy (Prediction adopts them)
        # depth is finite and >= 0 (checked above): valid = depth > 0, all True when its minimum is > 0
        valid = _frozen(np.ones(depth.shape, bool) if depth_min[0] > 0 else depth > 0)
        certify_depth(_frozen(depth), valid)  # so the Prediction does not check the depth a second time
        return Prediction(frame_ids=fid, extrinsics=extr, intrinsics=K, depth=_frozen(depth),
                          confidence=_frozen(conf), valid=valid, iterations=its, lost=lost,
                          backbone=backbone, pair_stats=pair_stats)
    except PredictionError as exc:
        raise MessageError(f"{name}: {exc}") from exc


# --------------------------------------------------------------------------- covariance
def covariance_from_uncertainty(u: Any, translation_norm: Any = 1.0, *, angular_std_deg: Any = None,
                                min_std_deg: float = 0.05, max_std_deg: float = 180.0,
                                min_translation_std: float = 1e-4) -> np.ndarray:
    """6x6 relative-pose covariance from the head's uncertainty, ROS ``PoseWithCovariance`` order.

    Mapping (documented contract of ``EdgeReliability.covariance``):

    * angular scale ``sigma`` [deg]: ``expm1(u)`` (the head's ``u`` is on the teacher's
      ``log(1 + error_deg)`` scale, so this inverts it to an angular error in degrees), or the
      given ``angular_std_deg`` (e.g. a calibrated error quantile) when not ``None``; clipped to
      ``[min_std_deg, max_std_deg]``;
    * rotation: isotropic, ``var = radians(sigma)^2`` [rad^2] on rotation about X, Y, Z;
    * translation: isotropic, ``std = max(2 |t| sin(radians(sigma) / 2), min_translation_std)``
      [world units], the chord swept by a translation of length ``|t|`` (``translation_norm``)
      turned by ``sigma``: the translation-direction error mapped to a displacement;
    * no cross terms, so the matrix is diagonal and positive definite.

    Args:
        u: ``(*)`` uncertainty (finite).
        translation_norm: ``(*)`` or scalar ``|t_ij|`` >= 0 in world units.

    Returns:
        ``(*, 36)`` float64, row-major 6x6 over ``(x, y, z, rot_x, rot_y, rot_z)``.
    """
    uu = np.asarray(u, dtype=np.float64)
    tn = np.asarray(translation_norm, dtype=np.float64)
    if not np.isfinite(uu).all():
        raise MessageError(f"u: non-finite uncertainty {uu[~np.isfinite(uu)].ravel()[:3].tolist()}")
    if not np.isfinite(tn).all() or (tn < 0).any():
        raise MessageError("translation_norm: must be finite and >= 0")
    if not 0 < min_std_deg <= max_std_deg <= 180.0:
        raise MessageError(f"min_std_deg/max_std_deg: need 0 < {min_std_deg} <= {max_std_deg} <= 180")
    if min_translation_std <= 0:
        raise MessageError(f"min_translation_std: {min_translation_std} must be > 0")
    if angular_std_deg is None:
        sigma = np.expm1(np.clip(uu, None, math.log1p(180.0)))
    else:
        sigma = np.asarray(angular_std_deg, dtype=np.float64)
        if not np.isfinite(sigma).all() or (sigma < 0).any():
            raise MessageError("angular_std_deg: must be finite and >= 0")
        sigma = np.broadcast_to(sigma, np.broadcast_shapes(sigma.shape, uu.shape))
    sigma = np.clip(sigma, min_std_deg, max_std_deg)
    sigma, tn = np.broadcast_arrays(sigma, tn)
    rad = np.radians(sigma)
    var_r = rad**2
    var_t = np.maximum(2.0 * tn * np.sin(rad / 2.0), min_translation_std) ** 2
    cov = np.zeros(sigma.shape + (6, 6))
    idx = np.arange(3)
    cov[..., idx, idx] = var_t[..., None]
    cov[..., idx + 3, idx + 3] = var_r[..., None]
    return cov.reshape(sigma.shape + (36,))


# --------------------------------------------------------------------------- edges
EDGE_DECISIONS: tuple[int, ...] = (0, 1, 2, 3)
"""``EdgeReliability`` KEEP, REFINE, PRUNE, REQUEST_VIEWS (the message's constants;
:mod:`geocond_core.control.decisions` uses the same values)."""


def edge_frame_ids(e: Any, prefix: str) -> tuple[int, int]:
    """``(frame_i, frame_j)`` of an ``EdgeReliability``; :class:`MessageError` naming the field
    under ``prefix`` for a frame id outside the int64 range of core frame ids, a self-edge, or a
    decision other than KEEP / REFINE / PRUNE / REQUEST_VIEWS."""
    i, j = _int_id(f"{prefix}.frame_i", e.frame_i), _int_id(f"{prefix}.frame_j", e.frame_j)
    if i == j:
        raise MessageError(f"{prefix}.frame_j: edge joins frame {i} to itself")
    if int(e.decision) not in EDGE_DECISIONS:
        raise MessageError(f"{prefix}.decision: {int(e.decision)} is not KEEP/REFINE/PRUNE/REQUEST_VIEWS (0..3)")
    return i, j
