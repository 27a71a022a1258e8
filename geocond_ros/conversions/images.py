"""Images and intrinsics: ``sensor_msgs/Image`` and ``sensor_msgs/CameraInfo`` <-> numpy."""

from __future__ import annotations

from typing import Any

import numpy as np

from sensor_msgs.msg import CameraInfo, Image

from geocond_ros.conversions._base import MAX_IMAGE_DIM, MessageError, _copy_header, _finite_f64, _u8, _u8_array

#: encoding -> (bytes per pixel, channel order of the stored bytes); ``32FC1`` is float.
_ENCODINGS: dict[str, int] = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "32FC1": 4}
COLOR_ENCODINGS: tuple[str, ...] = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")
"""Encodings read as ``(H, W, 3)`` uint8 RGB."""
_WRITABLE: tuple[str, ...] = ("rgb8", "bgr8", "mono8", "32FC1")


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
