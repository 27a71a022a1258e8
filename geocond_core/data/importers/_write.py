"""Shared writing of imported scenes: one place that turns frames into a scene folder.

Every importer builds a list of :class:`ImportedFrame` (image source path, OpenCV-convention
intrinsics, optional camera-from-world) and calls :func:`write_imported_scene`, which

* copies the source images into ``OUT/images`` (byte for byte; scene folders keep their files
  inside, the loader refuses paths that leave the folder) unless they must be rewritten
  (written as PNG): ``max_size`` downscales (INTER_AREA) and rescales ``K`` with the pixel-centre
  convention kept (``x' = (x + 0.5) s - 0.5``), an in-plane rotation or an undistortion was
  applied (the importer passes the rewritten pixels as ``image_array``);
* writes ``scene.json`` (one frame per line, floats by ``repr``: exact) and loads it back with
  :func:`geocond_core.data.scene_folder.load_scene_folder`, the format's contract.

Conventions: ``K`` (3, 3) pixels, centre of the top-left pixel at (0, 0) (OpenCV);
``cam_from_world`` (4, 4) OpenCV axes (x right, y down, z forward), world units of the source.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

from geocond_core.errors import InputError
from geocond_core.safe_io import write_bytes, write_text
from geocond_core.data.scene_folder import MIN_IMAGE_SIDE, SCENE_FILE, SceneFolder, load_scene_folder

__all__ = ["ImportFormatError", "ImportedFrame", "check_max_size", "write_imported_scene", "scale_intrinsics",
           "COLMAP_PIXEL_SHIFT"]

#: File conventions with the top-left pixel's centre at (0.5, 0.5) (COLMAP, nerfstudio,
#: instant-ngp): subtract this from cx, cy to reach OpenCV's (0, 0).
COLMAP_PIXEL_SHIFT = 0.5


class ImportFormatError(InputError):
    """A source file is malformed or unsupported; the message is one line naming the file
    (and the line where there is one)."""


@dataclass
class ImportedFrame:
    """One frame to write: ``image`` source path (absolute), ``K`` (3, 3) OpenCV convention,
    ``cam_from_world`` (4, 4) or None, ``name`` (kept in scene.json for provenance),
    ``image_array`` (H, W, 3) uint8 RGB when the pixels were rewritten by the importer."""

    image: Path
    K: np.ndarray
    cam_from_world: np.ndarray | None = None
    name: str = ""
    image_array: np.ndarray | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """``K`` of an image resized by ``(sx, sy)`` (OpenCV centres: ``c' = (c + 0.5) s - 0.5``)."""
    K2 = np.asarray(K, np.float64).copy()
    K2[0, 0] *= sx
    K2[0, 1] *= sx
    K2[1, 1] *= sy
    K2[0, 2] = (K2[0, 2] + 0.5) * sx - 0.5
    K2[1, 2] = (K2[1, 2] + 0.5) * sy - 0.5
    return K2


def _read_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ImportFormatError(f"{path}: cannot be decoded as an image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _dump(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _dump(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_dump(v) for v in x]
    if isinstance(x, np.ndarray):
        return _dump(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    return x


def check_max_size(max_size: int | None) -> None:
    """Refuse a ``max_size`` (the longer side, pixels) that no image can be downscaled to: :class:`InputError`
    unless None or an integer of at least :data:`~geocond_core.data.scene_folder.MIN_IMAGE_SIDE`."""
    if max_size is not None and (isinstance(max_size, bool) or not isinstance(max_size, (int, np.integer))
                                 or max_size < MIN_IMAGE_SIDE):
        raise InputError(f"max_size: expected an integer of at least {MIN_IMAGE_SIDE} (pixels of the longer side), "
                         f"got {max_size!r}")


def write_imported_scene(out: str | os.PathLike[str], frames: Sequence[ImportedFrame], *,
                         tuples: Sequence[Sequence[int]] | None = None, meta: dict[str, Any] | None = None,
                         max_size: int | None = None, overwrite: bool = False) -> SceneFolder:
    """Write ``frames`` as the scene folder ``out`` (ids 0..N-1 in the given order) and return it
    loaded. ``max_size``: downscale images whose longer side exceeds it (written as PNG under
    ``out/images``; an integer of at least :data:`~geocond_core.data.scene_folder.MIN_IMAGE_SIDE`, checked before
    anything is written). ``tuples``: optional explicit tuples (lists of positions). Refuses an
    existing ``scene.json`` unless ``overwrite``."""
    root = Path(out)
    check_max_size(max_size)
    if not frames:
        raise ImportFormatError(f"{root}: nothing to import (no frames)")
    if (root / SCENE_FILE).exists() and not overwrite:
        raise FileExistsError(f"{root / SCENE_FILE}: exists (use --overwrite)")
    root.mkdir(parents=True, exist_ok=True)
    docs = []
    for k, fr in enumerate(frames):
        K = np.asarray(fr.K, np.float64)
        img = fr.image_array
        if max_size is not None:
            if img is None:
                h, w = _image_size(fr.image)
            else:
                h, w = img.shape[:2]
            if max(h, w) > max_size:
                img = _read_rgb(fr.image) if img is None else img
                s = max_size / max(h, w)
                W, H = max(1, int(round(w * s))), max(1, int(round(h * s)))  # (the loader names a too thin image)
                img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
                K = scale_intrinsics(K, W / w, H / h)
        if img is not None:
            (root / "images").mkdir(exist_ok=True)
            rel = f"images/{k:06d}.png"
            ok, png = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2BGR))
            if not ok:
                raise OSError(f"{root / rel}: cannot encode image")
            write_bytes(root / rel, png.tobytes())  # temp file + rename: never through a planted link
            image_ref = rel
        else:  # scene folders keep their files inside (the loader refuses paths that leave it)
            (root / "images").mkdir(exist_ok=True)
            image_ref = f"images/{k:06d}{Path(fr.image).suffix.lower()}"
            if Path(fr.image).resolve() != (root / image_ref).resolve():
                write_bytes(root / image_ref, Path(fr.image).read_bytes())
        d: dict[str, Any] = {"id": k, "image": image_ref, "K": K}
        if fr.cam_from_world is not None:
            d["cam_from_world"] = np.asarray(fr.cam_from_world, np.float64)
        if fr.name:
            d["name"] = fr.name
        d |= fr.extra
        docs.append(_dump(d))
    lines = ["{", ' "frames": [']
    lines += ["  " + json.dumps(d) + ("," if i + 1 < len(docs) else "") for i, d in enumerate(docs)]
    lines.append(" ]")
    for key, value in (("tuples", [list(map(int, t)) for t in tuples] if tuples is not None else None),
                       ("meta", meta or None)):
        if value is not None:
            lines[-1] += ","
            lines.append(f' "{key}": ' + json.dumps(_dump(value)))
    lines.append("}")
    write_text(root / SCENE_FILE, "\n".join(lines) + "\n")
    return load_scene_folder(root)


def _image_size(path: Path) -> tuple[int, int]:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ImportFormatError(f"{path}: cannot be decoded as an image")
    return int(img.shape[0]), int(img.shape[1])


def find_image(directory: Path, name: str, where: str) -> Path:
    """``directory / name``, which must exist (else :class:`ImportFormatError` naming ``where``)."""
    p = Path(directory) / name
    if not p.is_file():
        raise ImportFormatError(f"{where}: image not found: {p}")
    return p.resolve()
