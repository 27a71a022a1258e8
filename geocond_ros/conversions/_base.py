"""Shared pieces of :mod:`geocond_ros.conversions`: tolerances, :class:`MessageError`, buffer helpers, time."""

from __future__ import annotations

import array
from typing import Any

import numpy as np

from builtin_interfaces.msg import Time
from std_msgs.msg import Header

from geocond_core.checks import ROTATION_TOL, check_shape
from geocond_core.errors import InputError

QUAT_NORM_TOL: float = 1e-3
"""Maximum ``| ||q|| - 1 |`` of a message quaternion (it is normalised once accepted)."""
MAX_IMAGE_DIM: int = 8192
"""Largest accepted image width or height in pixels (guards against absurd allocations)."""
_INT32_MAX = 2**31 - 1
_INT64_MAX = 2**63 - 1


class MessageError(InputError):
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
    check_shape(name, arr, shape, MessageError)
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

