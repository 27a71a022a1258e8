"""Strecha et al. (CVPR 2008) dense multi-view benchmark -> scene folders.

The layout of openMVG/SfM_quality_evaluation (and of ``shared/real/strecha``): one folder per
scene holding ``images/NAME.jpg`` and ``gt_dense_cameras/NAME.jpg.camera``; DIR is either one
such scene or a folder of them (each is written to ``OUT/<scene>``).

A ``.camera`` file has 9 lines of numbers::

    K (3 lines, pixels)   distortion (1 line, must be 0 0 0)
    R (3 lines, camera-to-world rotation)   C (1 line, camera centre, world, metres)
    width height

so ``cam_from_world = [R^T | -R^T C]``. ``K`` is used as written (no pixel-centre shift: the
benchmark's own convention is not stated; the COLMAP copy in ``shared/real`` holds the same
numbers). Images larger or smaller than ``width x height`` (e.g. a downscaled copy of the
3072 x 2048 originals) get ``K`` rescaled to their size.

Places: scenes sharing a place (castle-P19 / castle-P30, Herz-Jesus-P8 / Herz-Jesus-P25) get
the same ``meta.place`` (the name before ``-P<N>``), which ``geocond dataset build --from``
uses to keep splits disjoint by place.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import cv2
import numpy as np

from geocond_core.data.scene_folder import ROTATION_TOL, SceneFolder
from geocond_core.data.importers._write import ImportedFrame, ImportFormatError, scale_intrinsics, write_imported_scene

__all__ = ["import_strecha", "read_camera_file", "strecha_scenes", "place_of"]

_IMAGE_EXT = (".jpg", ".jpeg", ".png", ".JPG", ".JPEG", ".PNG")


def place_of(scene: str) -> str:
    """The place of a benchmark scene name (``castle-P30`` -> ``castle``)."""
    return re.sub(r"-P\d+$", "", scene)


def read_camera_file(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """``K (3, 3)``, ``cam_from_world (4, 4)``, ``(width, height)`` of one ``.camera`` file;
    malformed files raise :class:`ImportFormatError` ``FILE:LINE: what``."""
    path = Path(path)
    try:
        raw = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as e:
        raise ImportFormatError(f"{path}: cannot be read ({e.strerror})") from None
    lines = [(n, s.split()) for n, s in enumerate(raw, 1) if s.strip()]
    expect = [3, 3, 3, 3, 3, 3, 3, 3, 2]
    names = ["K row 1", "K row 2", "K row 3", "distortion", "R row 1", "R row 2", "R row 3", "C", "width height"]
    if len(lines) < 9:
        n = lines[-1][0] + 1 if lines else 1
        raise ImportFormatError(f"{path}:{n}: expected 9 lines (K, distortion, R, C, width height), got {len(lines)}")
    vals = []
    for (n, tok), k, name in zip(lines, expect, names):
        if len(tok) != k:
            raise ImportFormatError(f"{path}:{n}: {name}: expected {k} numbers, got {len(tok)}")
        try:
            v = [float(t) for t in tok]
        except ValueError:
            raise ImportFormatError(f"{path}:{n}: {name}: not a number: {' '.join(tok)!r}") from None
        if not np.isfinite(v).all():
            raise ImportFormatError(f"{path}:{n}: {name}: not finite")
        vals.append(v)
    K = np.array(vals[0:3])
    if K[0, 0] <= 0 or K[1, 1] <= 0 or np.any(K[[1, 2, 2], [0, 0, 1]] != 0) or K[2, 2] != 1:
        raise ImportFormatError(f"{path}:{lines[0][0]}: K: expected [[fx s cx] [0 fy cy] [0 0 1]] with fx, fy > 0")
    if any(vals[3]):
        raise ImportFormatError(f"{path}:{lines[3][0]}: distortion {vals[3]} is not zero (not supported)")
    R = np.array(vals[4:7])
    if np.abs(R @ R.T - np.eye(3)).max() > ROTATION_TOL or np.linalg.det(R) <= 0:
        raise ImportFormatError(f"{path}:{lines[4][0]}: R: not a proper rotation (tolerance {ROTATION_TOL})")
    C = np.array(vals[7])
    w, h = vals[8]
    if w != int(w) or h != int(h) or w <= 0 or h <= 0:
        raise ImportFormatError(f"{path}:{lines[8][0]}: width height: expected positive integers, got {vals[8]}")
    T = np.eye(4)
    T[:3, :3] = R.T
    T[:3, 3] = -R.T @ C
    return K, T, (int(w), int(h))


def strecha_scenes(directory: str | os.PathLike[str]) -> list[Path]:
    """Scene folders under ``directory`` (itself if it is one), sorted by name."""
    d = Path(directory)
    if (d / "gt_dense_cameras").is_dir():
        return [d]
    scenes = sorted(p for p in d.iterdir() if p.is_dir() and (p / "gt_dense_cameras").is_dir()) if d.is_dir() else []
    if not scenes:
        raise ImportFormatError(f"{d}: no benchmark scene (a folder with images/ and gt_dense_cameras/)")
    return scenes


def _import_scene(scene: Path, out: Path, max_size: int | None, overwrite: bool) -> SceneFolder:
    img_dir = scene / "images"
    if not img_dir.is_dir():
        raise ImportFormatError(f"{scene}: images/: folder not found")
    images = sorted(p for p in img_dir.iterdir() if p.suffix in _IMAGE_EXT)
    if not images:
        raise ImportFormatError(f"{img_dir}: no images")
    frames = []
    for img in images:
        cam = scene / "gt_dense_cameras" / (img.name + ".camera")
        if not cam.is_file():
            raise ImportFormatError(f"{cam}: camera file not found (for image {img})")
        K, T, (w, h) = read_camera_file(cam)
        im = cv2.imread(str(img), cv2.IMREAD_UNCHANGED)
        if im is None:
            raise ImportFormatError(f"{img}: cannot be decoded as an image")
        ih, iw = im.shape[:2]
        if (iw, ih) != (w, h):
            if abs(iw / w - ih / h) > 0.01:
                raise ImportFormatError(f"{cam}: camera is {w} x {h}, image {img.name} is {iw} x {ih} "
                                        "(not a rescaled copy)")
            K = scale_intrinsics(K, iw / w, ih / h)
        frames.append(ImportedFrame(img.resolve(), K, T, name=img.name))
    meta = {"source": "strecha", "scene": scene.name, "place": place_of(scene.name), "family": "strecha",
            "dir": str(scene.resolve())}
    return write_imported_scene(out, frames, meta=meta, max_size=max_size, overwrite=overwrite)


def import_strecha(directory: str | os.PathLike[str], out: str | os.PathLike[str], *,
                   max_size: int | None = None, overwrite: bool = False) -> list[SceneFolder]:
    """Import one benchmark scene (to ``out``) or a folder of them (to ``out/<scene>``)."""
    d, out = Path(directory), Path(out)
    scenes = strecha_scenes(d)
    if len(scenes) == 1 and scenes[0] == d:
        return [_import_scene(d, out, max_size, overwrite)]
    return [_import_scene(s, out / s.name, max_size, overwrite) for s in scenes]
