"""The user dataset format: a folder of images described by ``scene.json``.

Layout::

    FOLDER/
      scene.json
      images/000000.png ...     (any paths, relative to FOLDER)
      depth/000000.npy ...      (optional)

``scene.json``::

    {
      "frames": [
        {"id": 0,                       # int or str, unique
         "image": "images/000000.png",  # relative to FOLDER (absolute paths also accepted)
         "K": [[fx, s, cx], [0, fy, cy], [0, 0, 1]],   # pixels of the image, centres at
                                                        # integer coordinates (OpenCV)
         "cam_from_world": [[...4 x 4...]],  # optional (ground truth); OpenCV axes, metres
         "depth": "depth/000000.npy"}, # optional; (H, W) z-depth in the image grid,
        ...                             # <= 0 or non-finite = invalid
      ],
      "tuples": [[0, 1, 2], ...],       # optional, >= 2 ids each; default: sliding
                                        # windows of S frames, stride 1
      "meta": {...}                     # optional; free-form (renderer: family, trajectory,
    }                                   # seed, size)

Images are read and written with OpenCV (stored BGR on disk, RGB in memory). Loading
validates everything that can be checked without reading pixels (files exist, shapes,
finite values, proper rotations, unique ids, tuples naming known ids) and raises
:class:`SceneFolderError` naming the file, the frame and the field.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

SCENE_FILE = "scene.json"
#: Tolerance on ``R R^T = I`` for ground-truth rotations read from JSON.
ROTATION_TOL = 1e-4


class SceneFolderError(ValueError):
    """A scene folder is malformed; the message names the file, frame and field."""


FrameId = int | str


@dataclass(frozen=True, eq=False)
class FrameRecord:
    """One frame of a scene folder: ``id``; ``image`` absolute path; ``K`` (3, 3) float64;
    ``cam_from_world`` (4, 4) float64 or ``None``; ``depth`` absolute path or ``None``."""

    id: FrameId
    image: Path
    K: np.ndarray
    cam_from_world: np.ndarray | None = None
    depth: Path | None = None


@dataclass(frozen=True, eq=False)
class SceneFolder:
    """A loaded scene folder (see the module docstring for the format)."""

    root: Path
    frames: tuple[FrameRecord, ...]
    explicit_tuples: tuple[tuple[FrameId, ...], ...] | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_by_id", {f.id: i for i, f in enumerate(self.frames)})

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def ids(self) -> list[FrameId]:
        """Frame ids in file order."""
        return [f.id for f in self.frames]

    @property
    def has_ground_truth(self) -> bool:
        """Whether every frame has a ``cam_from_world``."""
        return all(f.cam_from_world is not None for f in self.frames)

    def index(self, frame_id: FrameId) -> int:
        """Position of ``frame_id`` in :attr:`frames`."""
        try:
            return self._by_id[frame_id]  # type: ignore[attr-defined]
        except KeyError:
            raise KeyError(f"frame id {frame_id!r} not in {self.root / SCENE_FILE}") from None

    def frame(self, frame_id: FrameId) -> FrameRecord:
        """The :class:`FrameRecord` of ``frame_id``."""
        return self.frames[self.index(frame_id)]

    def image(self, frame_id: FrameId) -> np.ndarray:
        """The frame's image as (H, W, 3) uint8 RGB."""
        path = self.frame(frame_id).image
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise SceneFolderError(f"{path}: frame {frame_id!r}: image: cannot be decoded")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def depth(self, frame_id: FrameId) -> np.ndarray:
        """The frame's depth map (H, W) float32 (<= 0 or non-finite = invalid)."""
        rec = self.frame(frame_id)
        if rec.depth is None:
            raise SceneFolderError(f"{self.root / SCENE_FILE}: frame {frame_id!r}: depth: "
                                   "this frame has no depth map")
        try:
            d = np.load(rec.depth, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise SceneFolderError(f"{rec.depth}: frame {frame_id!r}: depth: cannot be read "
                                   f"({e})") from None
        if d.ndim != 2 or not np.issubdtype(d.dtype, np.number):
            raise SceneFolderError(f"{rec.depth}: frame {frame_id!r}: depth: expected a 2-D "
                                   f"numeric array, got {d.dtype} {d.shape}")
        return d.astype(np.float32)

    def poses(self, frame_ids: Sequence[FrameId] | None = None) -> np.ndarray:
        """Ground-truth camera-from-world (N, 4, 4) of ``frame_ids`` (default: all)."""
        ids = self.ids if frame_ids is None else list(frame_ids)
        out = []
        for i in ids:
            T = self.frame(i).cam_from_world
            if T is None:
                raise SceneFolderError(f"{self.root / SCENE_FILE}: frame {i!r}: "
                                       "cam_from_world: missing (no ground truth)")
            out.append(T)
        return np.stack(out)

    def intrinsics(self, frame_ids: Sequence[FrameId] | None = None) -> np.ndarray:
        """Intrinsics (N, 3, 3) of ``frame_ids`` (default: all)."""
        ids = self.ids if frame_ids is None else list(frame_ids)
        return np.stack([self.frame(i).K for i in ids])

    def tuples(self, S: int | None = None) -> list[tuple[FrameId, ...]]:
        """The tuples of ``scene.json`` if it has them, else sliding windows of ``S`` frames
        with stride 1 in file order (``S`` required then, 2 <= S <= len)."""
        if self.explicit_tuples is not None:
            return list(self.explicit_tuples)
        if S is None:
            raise ValueError("S: scene.json has no tuples; give the window size S")
        S = int(S)
        if not 2 <= S <= len(self.frames):
            raise ValueError(f"S: window size must be in [2, {len(self.frames)}] (frames in "
                             f"{self.root / SCENE_FILE}), got {S}")
        ids = self.ids
        return [tuple(ids[i:i + S]) for i in range(len(ids) - S + 1)]

    def verify(self) -> None:
        """Read every image and depth map and check they decode and that depth maps have
        their image's size; raises :class:`SceneFolderError`."""
        for rec in self.frames:
            img = self.image(rec.id)
            if rec.depth is not None:
                d = self.depth(rec.id)
                if d.shape != img.shape[:2]:
                    raise SceneFolderError(
                        f"{rec.depth}: frame {rec.id!r}: depth: shape {d.shape} differs from "
                        f"the image's {img.shape[:2]}")


def _matrix(value: Any, shape: tuple[int, int], where: str, name: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise SceneFolderError(f"{where}: {name}: not a numeric matrix") from None
    if a.shape != shape:
        raise SceneFolderError(f"{where}: {name}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise SceneFolderError(f"{where}: {name}: contains non-finite values")
    return a


def _check_K(K: np.ndarray, where: str) -> None:
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise SceneFolderError(f"{where}: K: focal lengths must be > 0, got "
                               f"fx={K[0, 0]}, fy={K[1, 1]}")
    if np.any(K[[1, 2, 2], [0, 0, 1]] != 0) or K[2, 2] != 1:
        raise SceneFolderError(f"{where}: K: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")


def _check_pose(T: np.ndarray, where: str) -> None:
    if np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-9:
        raise SceneFolderError(f"{where}: cam_from_world: last row must be [0, 0, 0, 1]")
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > ROTATION_TOL or np.linalg.det(R) <= 0:
        raise SceneFolderError(f"{where}: cam_from_world: rotation block is not a proper "
                               f"rotation (tolerance {ROTATION_TOL})")


def _resolve(root: Path, value: Any, where: str, name: str, check: bool) -> Path:
    if not isinstance(value, str) or not value:
        raise SceneFolderError(f"{where}: {name}: expected a non-empty path string")
    p = Path(value)
    p = p if p.is_absolute() else root / p
    if check and not p.is_file():
        raise SceneFolderError(f"{where}: {name}: file not found: {p}")
    return p


def load_scene_folder(path: str | os.PathLike[str], *, check_files: bool = True) -> SceneFolder:
    """Load and validate a scene folder (the folder, or its ``scene.json``).

    ``check_files``: require every referenced image / depth file to exist. Pixels are not
    read; :meth:`SceneFolder.verify` does that.
    """
    p = Path(path)
    if p.is_dir():
        root, js = p, p / SCENE_FILE
    else:
        root, js = p.parent, p
    if not js.is_file():
        raise SceneFolderError(f"{js}: file not found")
    try:
        doc = json.loads(js.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SceneFolderError(f"{js}: not valid JSON ({e})") from None
    if not isinstance(doc, dict):
        raise SceneFolderError(f"{js}: top level must be an object")
    frames_doc = doc.get("frames")
    if not isinstance(frames_doc, list) or not frames_doc:
        raise SceneFolderError(f"{js}: frames: expected a non-empty list")
    frames: list[FrameRecord] = []
    seen: dict[FrameId, int] = {}
    for k, fd in enumerate(frames_doc):
        where = f"{js}: frames[{k}]"
        if not isinstance(fd, dict):
            raise SceneFolderError(f"{where}: expected an object")
        if "id" not in fd:
            raise SceneFolderError(f"{where}: id: missing")
        fid = fd["id"]
        if isinstance(fid, bool) or not isinstance(fid, (int, str)):
            raise SceneFolderError(f"{where}: id: expected an int or a string, got {fid!r}")
        where = f"{js}: frames[{k}] (id {fid!r})"
        if fid in seen:
            raise SceneFolderError(f"{where}: id: duplicate of frames[{seen[fid]}]")
        seen[fid] = k
        for req in ("image", "K"):
            if req not in fd:
                raise SceneFolderError(f"{where}: {req}: missing")
        image = _resolve(root, fd["image"], where, "image", check_files)
        K = _matrix(fd["K"], (3, 3), where, "K")
        _check_K(K, where)
        T = None
        if fd.get("cam_from_world") is not None:
            T = _matrix(fd["cam_from_world"], (4, 4), where, "cam_from_world")
            _check_pose(T, where)
        depth = None
        if fd.get("depth") is not None:
            depth = _resolve(root, fd["depth"], where, "depth", check_files)
        frames.append(FrameRecord(fid, image, K, T, depth))
    tuples = None
    if doc.get("tuples") is not None:
        td = doc["tuples"]
        if not isinstance(td, list):
            raise SceneFolderError(f"{js}: tuples: expected a list of lists of frame ids")
        tuples = []
        for k, tup in enumerate(td):
            where = f"{js}: tuples[{k}]"
            if not isinstance(tup, list) or len(tup) < 2:
                raise SceneFolderError(f"{where}: expected a list of at least 2 frame ids")
            for fid in tup:
                if isinstance(fid, bool) or not isinstance(fid, (int, str)) or fid not in seen:
                    raise SceneFolderError(f"{where}: unknown frame id {fid!r}")
            if len(set(tup)) != len(tup):
                raise SceneFolderError(f"{where}: repeats a frame id")
            tuples.append(tuple(tup))
        tuples = tuple(tuples)
    meta = doc.get("meta", {})
    if not isinstance(meta, dict):
        raise SceneFolderError(f"{js}: meta: expected an object")
    return SceneFolder(root, tuple(frames), tuples, meta)


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    return x


def write_scene_folder(path: str | os.PathLike[str], images: Sequence[np.ndarray] | np.ndarray,
                       K: np.ndarray, cam_from_world: np.ndarray | None = None,
                       depth: Sequence[np.ndarray] | np.ndarray | None = None, *,
                       ids: Sequence[FrameId] | None = None,
                       tuples: Sequence[Sequence[FrameId]] | None = None,
                       meta: dict[str, Any] | None = None,
                       overwrite: bool = False) -> SceneFolder:
    """Write a scene folder and return it loaded back.

    ``images`` N x (H, W, 3) uint8 RGB (written as PNG, ``images/NNNNNN.png``); ``K``
    (3, 3) shared or (N, 3, 3); ``cam_from_world`` (N, 4, 4) or ``None``; ``depth``
    N x (H, W) float (``depth/NNNNNN.npy``, float32) or ``None``; ``ids`` default 0..N-1;
    ``tuples`` optional list of frame-id lists; ``meta`` free-form JSON-able dict. Refuses a
    folder that already has a ``scene.json`` unless ``overwrite``.
    """
    root = Path(path)
    n = len(images)
    if n < 1:
        raise ValueError("images: need at least one image")
    if (root / SCENE_FILE).exists() and not overwrite:
        raise FileExistsError(f"{root / SCENE_FILE}: exists (pass overwrite=True)")
    Ks = np.asarray(K, np.float64)
    Ks = np.repeat(Ks[None], n, 0) if Ks.shape == (3, 3) else Ks
    if Ks.shape != (n, 3, 3):
        raise ValueError(f"K: expected (3, 3) or ({n}, 3, 3), got {Ks.shape}")
    if cam_from_world is not None:
        cam_from_world = np.asarray(cam_from_world, np.float64)
        if cam_from_world.shape != (n, 4, 4):
            raise ValueError(f"cam_from_world: expected ({n}, 4, 4), got "
                             f"{cam_from_world.shape}")
    if depth is not None and len(depth) != n:
        raise ValueError(f"depth: expected {n} maps, got {len(depth)}")
    ids = list(range(n)) if ids is None else list(ids)
    if len(ids) != n:
        raise ValueError(f"ids: expected {n} ids, got {len(ids)}")
    (root / "images").mkdir(parents=True, exist_ok=True)
    if depth is not None:
        (root / "depth").mkdir(parents=True, exist_ok=True)
    frames = []
    for i in range(n):
        img = np.asarray(images[i])
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"images[{i}]: expected (H, W, 3) uint8 RGB, got {img.dtype} "
                             f"{img.shape}")
        rel = f"images/{i:06d}.png"
        if not cv2.imwrite(str(root / rel), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
            raise OSError(f"{root / rel}: cannot write image")
        fd: dict[str, Any] = {"id": ids[i], "image": rel, "K": Ks[i]}
        if cam_from_world is not None:
            fd["cam_from_world"] = cam_from_world[i]
        if depth is not None:
            d = np.asarray(depth[i], np.float32)
            if d.shape != img.shape[:2]:
                raise ValueError(f"depth[{i}]: shape {d.shape} differs from the image's "
                                 f"{img.shape[:2]}")
            drel = f"depth/{i:06d}.npy"
            np.save(root / drel, d, allow_pickle=False)
            fd["depth"] = drel
        frames.append(fd)
    doc: dict[str, Any] = {"frames": frames}
    if tuples is not None:
        doc["tuples"] = [list(t) for t in tuples]
    if meta:
        doc["meta"] = meta
    doc = _jsonable(doc)
    # one frame per line: readable, diff-friendly, exact (floats are written by repr)
    lines = ["{", ' "frames": [']
    lines += ["  " + json.dumps(fd) + ("," if i + 1 < n else "")
              for i, fd in enumerate(doc["frames"])]
    lines.append(" ]")
    for key in ("tuples", "meta"):
        if key in doc:
            lines[-1] += ","
            lines.append(f' "{key}": ' + json.dumps(doc[key]))
    lines.append("}")
    tmp = root / (SCENE_FILE + ".tmp")
    tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    os.replace(tmp, root / SCENE_FILE)
    return load_scene_folder(root)
