"""COLMAP models (text or binary) -> scene folder, read with pycolmap.

``import_colmap(SPARSE_DIR, IMAGES_DIR, OUT)`` reads the model with
``pycolmap.Reconstruction`` (``cameras``, ``images`` and, in COLMAP >= 3.10, ``rigs`` /
``frames``, ``.txt`` or ``.bin``) and writes one frame per registered image, sorted by image name.

Conventions:

* COLMAP's ``cam_from_world`` is already camera-from-world in OpenCV axes (x right, y down,
  z forward); it is written as the 4 x 4 matrix ``[R | t]`` unchanged.
* COLMAP puts the centre of the top-left pixel at (0.5, 0.5), OpenCV (ours) at (0, 0):
  ``cx = cx_colmap - 0.5``, ``cy = cy_colmap - 0.5`` (focal lengths unchanged).
* ``PINHOLE`` and ``SIMPLE_PINHOLE`` are used as they are. ``SIMPLE_RADIAL``, ``RADIAL`` and
  ``OPENCV`` are undistorted to ``PINHOLE`` by ``pycolmap.undistort_images`` (the undistorted
  images are written into ``OUT/images`` as PNG), or refused with ``undistort=False``; any other model is
  refused with a message naming it.

Text models are checked line by line first (token counts, numbers) so that a malformed file
gets one line naming the file and the line; pycolmap then reads them.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from geocond_core.data.scene_folder import SceneFolder
from geocond_core.data.importers._write import COLMAP_PIXEL_SHIFT, ImportedFrame, ImportFormatError, find_image, write_imported_scene

__all__ = ["import_colmap", "frames_from_reconstruction", "check_text_model", "read_reconstruction",
           "PINHOLE_MODELS", "UNDISTORTABLE_MODELS"]

PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")
UNDISTORTABLE_MODELS = ("SIMPLE_RADIAL", "RADIAL", "OPENCV")


def _n_params(model: str) -> int | None:
    import pycolmap

    try:
        return len(pycolmap.Camera.create_from_model_name(1, model, 1.0, 2, 2).params)
    except Exception:  # unknown model name
        return None


def _data_lines(path: Path):
    with open(path, encoding="utf-8", errors="replace") as f:
        for n, line in enumerate(f, 1):
            s = line.strip()
            if s.startswith("#"):
                continue
            yield n, s


def _numbers(tokens: list[str], where: str, what: str) -> None:
    for t in tokens:
        try:
            v = float(t)
        except ValueError:
            raise ImportFormatError(f"{where}: {what}: not a number: {t!r}") from None
        if not np.isfinite(v):
            raise ImportFormatError(f"{where}: {what}: not finite: {t!r}")


def check_text_model(sparse_dir: Path) -> None:
    """Check ``cameras.txt`` / ``images.txt`` line by line (raises :class:`ImportFormatError`
    ``FILE:LINE: what``); ``points3D.txt`` only needs to exist."""
    cams = sparse_dir / "cameras.txt"
    for n, s in _data_lines(cams):
        if not s:
            continue
        where = f"{cams}:{n}"
        tok = s.split()
        if len(tok) < 4:
            raise ImportFormatError(f"{where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS..., got {len(tok)} fields")
        if not tok[0].isdigit() or not tok[2].isdigit() or not tok[3].isdigit():
            raise ImportFormatError(f"{where}: CAMERA_ID, WIDTH and HEIGHT must be integers: {s!r}")
        k = _n_params(tok[1])
        if k is None:
            raise ImportFormatError(f"{where}: unknown camera model {tok[1]!r}")
        if len(tok) - 4 != k:
            raise ImportFormatError(f"{where}: model {tok[1]} takes {k} parameters, got {len(tok) - 4}")
        _numbers(tok[4:], where, "camera parameters")
    imgs = sparse_dir / "images.txt"
    expect_points = False
    for n, s in _data_lines(imgs):
        where = f"{imgs}:{n}"
        if expect_points:
            tok = s.split()
            if len(tok) % 3:
                raise ImportFormatError(f"{where}: POINTS2D line must hold (X, Y, POINT3D_ID) triples, got "
                                        f"{len(tok)} fields")
            _numbers(tok, where, "POINTS2D")
            expect_points = False
            continue
        if not s:
            continue
        tok = s.split()
        if len(tok) < 10:
            raise ImportFormatError(f"{where}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got "
                                    f"{len(tok)} fields")
        if not tok[0].isdigit() or not tok[8].isdigit():
            raise ImportFormatError(f"{where}: IMAGE_ID and CAMERA_ID must be integers: {s!r}")
        _numbers(tok[1:8], where, "pose")
        q = np.array(tok[1:5], float)
        if abs(np.linalg.norm(q) - 1.0) > 1e-3:
            raise ImportFormatError(f"{where}: quaternion QW QX QY QZ is not unit (norm {np.linalg.norm(q):.6g})")
        expect_points = True


def read_reconstruction(sparse_dir: str | os.PathLike[str]) -> Any:
    """``pycolmap.Reconstruction`` of a text or binary model folder (errors name the folder)."""
    import pycolmap

    d = Path(sparse_dir)
    if not d.is_dir():
        raise ImportFormatError(f"{d}: not a folder (expected a COLMAP sparse model)")
    has_txt = all((d / f"{n}.txt").is_file() for n in ("cameras", "images"))
    has_bin = all((d / f"{n}.bin").is_file() for n in ("cameras", "images"))
    if not (has_txt or has_bin):
        raise ImportFormatError(f"{d}: no COLMAP model (cameras.txt/images.txt or cameras.bin/images.bin)")
    if has_txt and not has_bin:
        check_text_model(d)
    try:
        return pycolmap.Reconstruction(str(d))
    except Exception as e:  # pycolmap raises ValueError/RuntimeError with COLMAP's check message
        msg = " ".join(str(e).split())
        raise ImportFormatError(f"{d}: pycolmap cannot read the model: {msg}") from None


def _K(camera: Any, where: str) -> np.ndarray:
    model = camera.model.name
    p = np.asarray(camera.params, np.float64)
    if model == "SIMPLE_PINHOLE":
        fx = fy = p[0]
        cx, cy = p[1], p[2]
    elif model == "PINHOLE":
        fx, fy, cx, cy = p
    else:
        raise ImportFormatError(f"{where}: camera model {model} is not a pinhole")
    return np.array([[fx, 0.0, cx - COLMAP_PIXEL_SHIFT], [0.0, fy, cy - COLMAP_PIXEL_SHIFT], [0.0, 0.0, 1.0]])


def frames_from_reconstruction(rec: Any, images_dir: Path, where: str) -> list[ImportedFrame]:
    """One :class:`ImportedFrame` per image with a pose, sorted by name (pinhole cameras only)."""
    frames = []
    for img in sorted(rec.images.values(), key=lambda im: im.name):
        if not img.has_pose:
            continue
        cam = rec.cameras[img.camera_id]
        T = np.eye(4)
        T[:3] = np.asarray(img.cam_from_world().matrix(), np.float64)
        frames.append(ImportedFrame(find_image(images_dir, img.name, f"{where}: image {img.name!r}"),
                                    _K(cam, f"{where}: camera {img.camera_id}"), T, name=img.name))
    if not frames:
        raise ImportFormatError(f"{where}: the model has no registered images")
    return frames


def _models(rec: Any) -> set[str]:
    return {rec.cameras[im.camera_id].model.name for im in rec.images.values() if im.has_pose}


def import_colmap(sparse_dir: str | os.PathLike[str], images_dir: str | os.PathLike[str],
                  out: str | os.PathLike[str], *, undistort: bool = True, max_size: int | None = None,
                  overwrite: bool = False, meta: dict[str, Any] | None = None,
                  _rec: Any = None) -> SceneFolder:
    """Import a COLMAP model (see the module docstring); returns the written scene folder."""
    import pycolmap

    sparse_dir, images_dir, out = Path(sparse_dir), Path(images_dir), Path(out)
    rec = read_reconstruction(sparse_dir) if _rec is None else _rec
    models = _models(rec)
    bad = sorted(models - set(PINHOLE_MODELS) - set(UNDISTORTABLE_MODELS))
    if bad:
        raise ImportFormatError(f"{sparse_dir}: camera model {', '.join(bad)} is not supported (pinhole models are "
                                f"imported as they are; {', '.join(UNDISTORTABLE_MODELS)} are undistorted)")
    meta = dict(meta or {}) | {"source": "colmap", "sparse": str(sparse_dir.resolve()),
                               "pixel_centre_shift": -COLMAP_PIXEL_SHIFT}
    if not models - set(PINHOLE_MODELS):
        frames = frames_from_reconstruction(rec, images_dir, str(sparse_dir))
        return write_imported_scene(out, frames, meta=meta, max_size=max_size, overwrite=overwrite)
    if not undistort:
        raise ImportFormatError(f"{sparse_dir}: camera model {', '.join(sorted(models - set(PINHOLE_MODELS)))} "
                                "has distortion (undistortion disabled)")
    meta["undistorted"] = sorted(models - set(PINHOLE_MODELS))
    with tempfile.TemporaryDirectory() as tmp:
        src = sparse_dir
        if _rec is not None:  # an in-memory model (sfm importer): write it for the undistorter
            src = Path(tmp) / "model"
            src.mkdir()
            rec.write_binary(str(src))
        und = Path(tmp) / "undistorted"
        try:
            pycolmap.undistort_images(str(und), str(src), str(images_dir))
        except Exception as e:
            raise ImportFormatError(f"{sparse_dir}: undistortion failed: {' '.join(str(e).split())}") from None
        rec = read_reconstruction(und / "sparse")
        frames = frames_from_reconstruction(rec, und / "images", str(sparse_dir))
        for fr in frames:  # the undistorted pixels, written into the scene folder as PNG
            fr.image_array = _rgb(fr.image)
        return write_imported_scene(out, frames, meta=meta, max_size=max_size, overwrite=overwrite)


def _rgb(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ImportFormatError(f"{path}: cannot decode the undistorted image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
