"""nerfstudio / instant-ngp ``transforms.json`` -> scene folder.

Conventions:

* ``transform_matrix`` is camera-to-world in OpenGL axes (x right, y up, z back). OpenCV axes
  (x right, y down, z forward) are reached by flipping y and z:
  ``world_from_cam_cv = transform_matrix @ diag(1, -1, -1, 1)``, and the scene folder's
  ``cam_from_world = inv(world_from_cam_cv)``.
* Intrinsics per frame or global (frame keys win): ``fl_x`` / ``fl_y`` (``fl_y`` defaults to
  ``fl_x``), ``cx`` / ``cy`` (default ``w / 2``, ``h / 2``); or instant-ngp's ``camera_angle_x``
  (``fl_x = w / (2 tan(camera_angle_x / 2))``, ``camera_angle_y`` likewise for ``fl_y``).
  Both formats put the centre of the top-left pixel at (0.5, 0.5): ``cx = cx_file - 0.5``.
* Non-zero distortion (``k1`` .. ``k4``, ``p1``, ``p2``) is refused (undistort the images first).
* ``file_path`` is relative to the file's folder; a path without extension (Blender synthetic
  sets) gets ``.png``. Image size from ``w`` / ``h`` or, if absent, from the image file.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from geocond_core.data.scene_folder import SceneFolder
from geocond_core.data.importers._write import COLMAP_PIXEL_SHIFT, ImportedFrame, ImportFormatError, write_imported_scene

__all__ = ["import_nerfstudio", "GL_TO_CV"]

#: Right-multiplying a camera-to-world matrix in OpenGL axes by this gives OpenCV axes.
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])
_DISTORTION = ("k1", "k2", "k3", "k4", "p1", "p2")


def _frame_lines(text: str) -> list[int]:
    """Line number (1-based) of each element of the top-level ``frames`` array (best effort)."""
    m = re.search(r'"frames"\s*:\s*\[', text)
    if not m:
        return []
    dec = json.JSONDecoder()
    pos, lines = m.end(), []
    while True:
        while pos < len(text) and text[pos] in " \t\r\n,":
            pos += 1
        if pos >= len(text) or text[pos] == "]":
            return lines
        lines.append(text.count("\n", 0, pos) + 1)
        try:
            _, pos = dec.raw_decode(text, pos)
        except json.JSONDecodeError:
            return lines


def _num(d: dict, key: str, where: str) -> float | None:
    if key not in d or d[key] is None:
        return None
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise ImportFormatError(f"{where}: {key}: expected a finite number, got {v!r}")
    return float(v)


def import_nerfstudio(transforms: str | os.PathLike[str], out: str | os.PathLike[str], *,
                      max_size: int | None = None, overwrite: bool = False) -> SceneFolder:
    """Import ``transforms.json`` (see the module docstring); returns the written scene folder."""
    path = Path(transforms)
    if path.is_dir():
        path = path / "transforms.json"
    if not path.is_file():
        raise ImportFormatError(f"{path}: file not found")
    text = path.read_text(encoding="utf-8", errors="replace")
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise ImportFormatError(f"{path}:{e.lineno}: not valid JSON ({e.msg}, column {e.colno})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("frames"), list) or not doc["frames"]:
        raise ImportFormatError(f"{path}:1: expected an object with a non-empty 'frames' list")
    lines = _frame_lines(text)
    base = path.parent
    frames = []
    for k, fd in enumerate(doc["frames"]):
        line = lines[k] if k < len(lines) else 1
        where = f"{path}:{line}: frames[{k}]"
        if not isinstance(fd, dict):
            raise ImportFormatError(f"{where}: expected an object")
        g = {**doc, **fd}  # frame keys override the global ones
        fp = fd.get("file_path")
        if not isinstance(fp, str) or not fp:
            raise ImportFormatError(f"{where}: file_path: missing")
        img = (base / fp).resolve()
        if not img.is_file() and not img.suffix and img.with_suffix(".png").is_file():
            img = img.with_suffix(".png")
        if not img.is_file():
            raise ImportFormatError(f"{where}: file_path: image not found: {img}")
        try:
            M = np.asarray(fd.get("transform_matrix"), np.float64)
        except (TypeError, ValueError):
            raise ImportFormatError(f"{where}: transform_matrix: not a numeric 4 x 4 matrix") from None
        if M.shape == (3, 4):
            M = np.vstack([M, [0.0, 0.0, 0.0, 1.0]])
        if M.shape != (4, 4) or not np.isfinite(M).all():
            raise ImportFormatError(f"{where}: transform_matrix: expected a finite 4 x 4 matrix, got shape {M.shape}")
        R = M[:3, :3]
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-4 or np.linalg.det(R) <= 0:
            raise ImportFormatError(f"{where}: transform_matrix: rotation block is not a proper rotation "
                                    "(scaled or sheared camera-to-world)")
        for key in _DISTORTION:
            v = _num(g, key, where)
            if v:
                raise ImportFormatError(f"{where}: {key} = {v}: distorted cameras are not supported "
                                        "(undistort the images first)")
        w, h = _num(g, "w", where), _num(g, "h", where)
        if w is None or h is None:
            im = cv2.imread(str(img), cv2.IMREAD_UNCHANGED)
            if im is None:
                raise ImportFormatError(f"{where}: file_path: cannot be decoded as an image: {img}")
            h, w = float(im.shape[0]), float(im.shape[1])
        fx, fy = _num(g, "fl_x", where), _num(g, "fl_y", where)
        ax, ay = _num(g, "camera_angle_x", where), _num(g, "camera_angle_y", where)
        if fx is None and ax is not None:
            fx = 0.5 * w / np.tan(0.5 * ax)
        if fy is None and ay is not None:
            fy = 0.5 * h / np.tan(0.5 * ay)
        if fx is None:
            raise ImportFormatError(f"{where}: no focal length (fl_x or camera_angle_x, per frame or global)")
        fy = fx if fy is None else fy
        cx, cy = _num(g, "cx", where), _num(g, "cy", where)
        cx = 0.5 * w if cx is None else cx
        cy = 0.5 * h if cy is None else cy
        if fx <= 0 or fy <= 0:
            raise ImportFormatError(f"{where}: focal lengths must be > 0, got {fx}, {fy}")
        K = np.array([[fx, 0.0, cx - COLMAP_PIXEL_SHIFT], [0.0, fy, cy - COLMAP_PIXEL_SHIFT], [0.0, 0.0, 1.0]])
        T = np.linalg.inv(M @ GL_TO_CV)
        T[3] = (0.0, 0.0, 0.0, 1.0)
        frames.append(ImportedFrame(img, K, T, name=fp))
    meta: dict[str, Any] = {"source": "nerfstudio", "file": str(path.resolve()),
                            "pixel_centre_shift": -COLMAP_PIXEL_SHIFT}
    return write_imported_scene(out, frames, meta=meta, max_size=max_size, overwrite=overwrite)
