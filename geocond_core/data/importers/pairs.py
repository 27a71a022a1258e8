"""Relative-pose pair lists of the SuperGlue / LoFTR evaluations -> scene folder.

One line per pair, whitespace-separated (``#`` comments and blank lines skipped)::

    name0 name1 rot0 rot1 K0[9] K1[9] T_0to1[16]

``K`` row-major in pixels (OpenCV centres, as those evaluations use them: no shift);
``T_0to1`` row-major 4 x 4, camera 0 -> camera 1 (``x_1 = T_0to1 x_0``), metres. ``rot0`` /
``rot1`` (0..3) are the number of 90-degree counter-clockwise turns of the evaluation's EXIF
fix: the image is turned with ``np.rot90(img, rot)`` and rewritten, ``K`` and the camera are
turned with it (``K' = A K Rz^T``, ``cam'_from_world = Rz cam_from_world`` per turn, where
``A`` maps old to new pixels and ``Rz`` turns the camera by -90 degrees about its z axis).

Every pair becomes its own two frames (pair k: frame ``2k`` with ``cam_from_world = I`` and
frame ``2k + 1`` with ``T_0to1``) and one explicit 2-frame tuple, since the pairs of such a list
share no world frame. Images are copied into the folder (rewritten when turned or downscaled).
The scene-folder loader requires one image size per tuple: a pair whose two images differ in size
(after turning) is refused by it.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from geocond_core.data.scene_folder import ROTATION_TOL, SceneFolder
from geocond_core.data.importers._write import ImportedFrame, ImportFormatError, find_image, write_imported_scene

__all__ = ["import_pairs", "parse_pairs", "turn_camera"]

_RZ = np.array([[0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def turn_camera(K: np.ndarray, T: np.ndarray, width: int, height: int, rot: int) -> tuple[np.ndarray, np.ndarray]:
    """``K``, ``cam_from_world`` of an image turned by ``np.rot90(img, rot)`` (``width`` x
    ``height`` before turning); pixel ``(x, y) -> (y, w - 1 - x)`` per turn."""
    K, T = np.asarray(K, np.float64).copy(), np.asarray(T, np.float64).copy()
    w, h = int(width), int(height)
    for _ in range(int(rot) % 4):
        A = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, w - 1.0], [0.0, 0.0, 1.0]])
        K = A @ K @ _RZ[:3, :3].T
        K[np.abs(K) < 1e-15] = 0.0
        T = _RZ @ T
        w, h = h, w
    return K, T


def parse_pairs(path: str | os.PathLike[str]) -> list[dict]:
    """Rows ``{line, name0, name1, rot0, rot1, K0, K1, T_0to1}``; malformed lines raise
    :class:`ImportFormatError` ``FILE:LINE: what``."""
    path = Path(path)
    if not path.is_file():
        raise ImportFormatError(f"{path}: file not found")
    rows = []
    with open(path, encoding="utf-8", errors="replace") as f:
        for n, line in enumerate(f, 1):
            s = line.split("#", 1)[0].strip()
            if not s:
                continue
            where = f"{path}:{n}"
            tok = s.split()
            if len(tok) != 38:
                raise ImportFormatError(f"{where}: expected 38 fields (name0 name1 rot0 rot1 K0[9] K1[9] "
                                        f"T_0to1[16]), got {len(tok)}")
            try:
                rot = [int(tok[2]), int(tok[3])]
            except ValueError:
                raise ImportFormatError(f"{where}: rot0, rot1 must be integers 0..3, got {tok[2]!r} {tok[3]!r}") from None
            if not all(0 <= r <= 3 for r in rot):
                raise ImportFormatError(f"{where}: rot0, rot1 must be in 0..3, got {rot}")
            try:
                v = np.array([float(t) for t in tok[4:]])
            except ValueError as e:
                raise ImportFormatError(f"{where}: not a number ({e})") from None
            if not np.isfinite(v).all():
                raise ImportFormatError(f"{where}: non-finite number")
            K0, K1, T = v[:9].reshape(3, 3), v[9:18].reshape(3, 3), v[18:].reshape(4, 4)
            for name, K in (("K0", K0), ("K1", K1)):
                if K[0, 0] <= 0 or K[1, 1] <= 0 or np.any(K[[1, 2, 2], [0, 0, 1]] != 0) or K[2, 2] != 1:
                    raise ImportFormatError(f"{where}: {name}: expected [fx s cx 0 fy cy 0 0 1] with fx, fy > 0")
            R = T[:3, :3]
            if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9 or np.abs(R @ R.T - np.eye(3)).max() > ROTATION_TOL \
                    or np.linalg.det(R) <= 0:
                raise ImportFormatError(f"{where}: T_0to1: not a rigid transform (last row 0 0 0 1, proper rotation)")
            rows.append({"line": n, "name0": tok[0], "name1": tok[1], "rot0": rot[0], "rot1": rot[1],
                         "K0": K0, "K1": K1, "T_0to1": T})
    if not rows:
        raise ImportFormatError(f"{path}: no pairs")
    return rows


def _frame(images_dir: Path, name: str, K: np.ndarray, T: np.ndarray, rot: int, where: str) -> ImportedFrame:
    img_path = find_image(images_dir, name, where)
    if rot == 0:
        return ImportedFrame(img_path, K, T, name=name)
    img = cv2.imread(str(img_path), cv2.IMREAD_COLOR)
    if img is None:
        raise ImportFormatError(f"{where}: cannot decode image {img_path}")
    h, w = img.shape[:2]
    K2, T2 = turn_camera(K, T, w, h, rot)
    arr = np.ascontiguousarray(np.rot90(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), rot))
    return ImportedFrame(img_path, K2, T2, name=name, image_array=arr, extra={"rot": rot})


def import_pairs(pairs_txt: str | os.PathLike[str], images_dir: str | os.PathLike[str],
                 out: str | os.PathLike[str], *, max_size: int | None = None,
                 overwrite: bool = False) -> SceneFolder:
    """Import a pair list (see the module docstring); returns the written scene folder."""
    pairs_txt, images_dir = Path(pairs_txt), Path(images_dir)
    frames, tuples = [], []
    for k, r in enumerate(parse_pairs(pairs_txt)):
        where = f"{pairs_txt}:{r['line']}"
        frames.append(_frame(images_dir, r["name0"], r["K0"], np.eye(4), r["rot0"], where))
        frames.append(_frame(images_dir, r["name1"], r["K1"], r["T_0to1"], r["rot1"], where))
        tuples.append([2 * k, 2 * k + 1])
    meta = {"source": "pairs", "file": str(pairs_txt.resolve()), "family": "pairs"}
    return write_imported_scene(out, frames, tuples=tuples, meta=meta, max_size=max_size, overwrite=overwrite)
