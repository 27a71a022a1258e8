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
validates everything that can be checked without decoding pixels (files exist, image sizes from
their headers, shapes, finite values, proper rotations, plausible intrinsics for the image size,
unique ids, tuples naming known ids and one image size per tuple) and raises
:class:`SceneFolderError` naming the file, the frame and the field.

Paths must stay inside the folder: an absolute path, a ``..`` or a symbolic link that leads out
of it is refused unless ``allow_outside=True``. A missing file and one that is not an image give
the same message ("missing or not a readable image"), so a scene file cannot probe which paths
exist elsewhere. Size guards (:class:`geocond_core.errors.Limits`): image pixels, frames, the
size of ``scene.json`` and of depth files.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

from geocond_core.errors import GeoCondError, Limits, SizeLimitError, limits as current_limits
from geocond_core.checks import ROTATION_TOL as _PREDICTION_ROTATION_TOL

SCENE_FILE = "scene.json"
#: Tolerance on ``||R^T R - I||_F`` for ground-truth rotations read from JSON: the same norm and
#: tolerance as :data:`geocond_core.checks.ROTATION_TOL` (the prediction schema's), so what loads here passes there.
ROTATION_TOL = _PREDICTION_ROTATION_TOL
#: Smallest image side accepted (pixels): features and matching need some extent.
MIN_IMAGE_SIDE = 4
#: Plausible focal lengths: ``FOCAL_RANGE[0] * max(W, H) <= f <= FOCAL_RANGE[1] * max(W, H)``
#: (about a 168 deg to a 0.06 deg field of view).
FOCAL_RANGE = (0.05, 1000.0)
#: The principal point may lie at most this many image sizes outside the image.
PRINCIPAL_POINT_MARGIN = 1.0


class SceneFolderError(GeoCondError, ValueError):
    """A scene folder is malformed; the message names the file, frame and field."""


FrameId = int | str


@dataclass(frozen=True, eq=False)
class FrameRecord:
    """One frame of a scene folder: ``id``; ``image`` absolute path; ``K`` (3, 3) float64;
    ``cam_from_world`` (4, 4) float64 or ``None``; ``depth`` absolute path or ``None``;
    ``size`` the image's ``(W, H)`` from its header (``None`` when files were not checked)."""

    id: FrameId
    image: Path
    K: np.ndarray
    cam_from_world: np.ndarray | None = None
    depth: Path | None = None
    size: tuple[int, int] | None = None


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
        """The frame's image as (H, W, 3) uint8 RGB (its size checked before decoding)."""
        rec = self.frame(frame_id)
        where = f"{self.root / SCENE_FILE}: frame {frame_id!r}"
        size = rec.size or image_size(rec.image, where)
        img = cv2.imread(str(rec.image), cv2.IMREAD_COLOR) if rec.image.is_file() else None
        if img is None:
            raise SceneFolderError(_unreadable(where, "image", rec.image, self.root))
        if (img.shape[1], img.shape[0]) != size:
            raise SceneFolderError(f"{where}: image: {rec.image} decodes to {img.shape[1]}x{img.shape[0]}, "
                                   f"its header says {size[0]}x{size[1]}")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def depth(self, frame_id: FrameId) -> np.ndarray:
        """The frame's depth map (H, W) float32 (<= 0 or non-finite = invalid)."""
        rec = self.frame(frame_id)
        if rec.depth is None:
            raise SceneFolderError(f"{self.root / SCENE_FILE}: frame {frame_id!r}: depth: "
                                   "this frame has no depth map")
        where = f"{self.root / SCENE_FILE}: frame {frame_id!r}"
        lim = current_limits()
        try:
            if rec.depth.stat().st_size > lim.max_file_bytes:
                raise SizeLimitError(f"{where}: depth: {rec.depth} is {rec.depth.stat().st_size} bytes, above "
                                     f"the limit of {lim.max_file_bytes} (GEOCOND_MAX_FILE_BYTES)")
            m = np.load(rec.depth, allow_pickle=False, mmap_mode="r")
        except (OSError, ValueError):
            raise SceneFolderError(_unreadable(where, "depth", rec.depth, self.root, "depth map (.npy)")) from None
        if m.ndim != 2 or not (np.issubdtype(m.dtype, np.floating) or np.issubdtype(m.dtype, np.integer)):
            raise SceneFolderError(f"{where}: depth: {rec.depth}: expected a 2-D real-valued array, got "
                                   f"{m.dtype} {m.shape}")
        if m.shape[0] * m.shape[1] > lim.max_image_pixels:
            raise SizeLimitError(f"{where}: depth: {rec.depth} is {m.shape[1]}x{m.shape[0]}, above the limit of "
                                 f"{lim.max_image_pixels} pixels (GEOCOND_MAX_IMAGE_PIXELS)")
        if rec.size is not None and (m.shape[1], m.shape[0]) != rec.size:
            raise SceneFolderError(f"{where}: depth: shape {m.shape} of {rec.depth.name} differs from the image's "
                                   f"{(rec.size[1], rec.size[0])}")
        d = np.array(m, dtype=np.float32)
        if not (np.isfinite(d) & (d > 0)).any():
            raise SceneFolderError(f"{where}: depth: {rec.depth}: no valid value (every pixel is non-finite "
                                   "or <= 0); leave the depth out instead")
        return d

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


def _check_K(K: np.ndarray, where: str, size: tuple[int, int] | None = None) -> None:
    """Pinhole form, positive focal lengths and, with the image ``size`` (W, H), a plausible field
    of view (:data:`FOCAL_RANGE`) and principal point (:data:`PRINCIPAL_POINT_MARGIN`)."""
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise SceneFolderError(f"{where}: K: focal lengths must be > 0, got "
                               f"fx={K[0, 0]}, fy={K[1, 1]}")
    if np.any(K[[1, 2, 2], [0, 0, 1]] != 0) or K[2, 2] != 1:
        raise SceneFolderError(f"{where}: K: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    if size is None:
        return
    W, H = size
    side = max(W, H)
    lo, hi = FOCAL_RANGE[0] * side, FOCAL_RANGE[1] * side
    for name, f in (("fx", K[0, 0]), ("fy", K[1, 1])):
        if not lo <= f <= hi:
            raise SceneFolderError(f"{where}: K: {name} = {f:g} px is implausible for a {W}x{H} image "
                                   f"(expected {lo:g} to {hi:g} px)")
    m = PRINCIPAL_POINT_MARGIN
    if not (-m * W <= K[0, 2] <= (1 + m) * W and -m * H <= K[1, 2] <= (1 + m) * H):
        raise SceneFolderError(f"{where}: K: principal point ({K[0, 2]:g}, {K[1, 2]:g}) lies far outside the "
                               f"{W}x{H} image")
    if abs(K[0, 1]) > hi:
        raise SceneFolderError(f"{where}: K: skew {K[0, 1]:g} is implausible for a {W}x{H} image")


def _check_pose(T: np.ndarray, where: str) -> None:
    if np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-9:
        raise SceneFolderError(f"{where}: cam_from_world: last row must be [0, 0, 0, 1]")
    R = T[:3, :3]
    if np.linalg.norm(R.T @ R - np.eye(3)) > ROTATION_TOL or np.linalg.det(R) <= 0:
        raise SceneFolderError(f"{where}: cam_from_world: rotation block is not a proper "
                               f"rotation (||R^T R - I||_F > {ROTATION_TOL:g})")


def _unreadable(where: str, name: str, path: Path, root: Path, kind: str = "image") -> str:
    """One message for a file that is missing and one that does not decode (no existence probe)."""
    try:
        shown = path.relative_to(root)
    except ValueError:
        shown = path
    return f"{where}: {name}: {shown}: missing or not a readable {kind}"


def image_size(path: Path, where: str, root: Path | None = None, limits: Limits | None = None) -> tuple[int, int]:
    """``(W, H)`` of an image from its header (nothing decoded), checked against the size guards:
    at least :data:`MIN_IMAGE_SIDE` per side, at most ``limits.max_image_pixels``."""
    from PIL import Image, UnidentifiedImageError

    lim = limits or current_limits()
    try:
        Image.MAX_IMAGE_PIXELS = None  # the size is checked below, with our limit and message
        with Image.open(path) as im:
            W, H = (int(v) for v in im.size)
    except (OSError, UnidentifiedImageError, ValueError):
        raise SceneFolderError(_unreadable(where, "image", path, root or path.parent)) from None
    name = path.name
    if W * H > lim.max_image_pixels:
        raise SizeLimitError(f"{where}: image: {name} is {W}x{H}, above the limit of {lim.max_image_pixels} pixels "
                             "(GEOCOND_MAX_IMAGE_PIXELS)")
    if min(W, H) < MIN_IMAGE_SIDE:
        raise SceneFolderError(f"{where}: image: {name} is {W}x{H}; at least {MIN_IMAGE_SIDE} x {MIN_IMAGE_SIDE} "
                               "pixels are needed")
    return W, H


def _resolve(root: Path, value: Any, where: str, name: str, check: bool, allow_outside: bool = False) -> Path:
    """``root / value``, refused when it leaves ``root`` (absolute, ``..`` or a link out) unless
    ``allow_outside``; with ``check`` it must be a file (else the one "missing" message)."""
    if not isinstance(value, str) or not value:
        raise SceneFolderError(f"{where}: {name}: expected a non-empty path string")
    p = Path(value)
    if not allow_outside:
        if p.is_absolute() or ".." in p.parts:
            raise SceneFolderError(f"{where}: {name}: {value!r} leaves the scene folder (paths are relative to it; "
                                   "allow_outside=True accepts it)")
        full = root / p
        try:
            inside = full.resolve().is_relative_to(root.resolve())
        except (OSError, RuntimeError):
            inside = False
        if not inside:
            raise SceneFolderError(f"{where}: {name}: {value!r} leads out of the scene folder through a symbolic "
                                   "link (allow_outside=True accepts it)")
    full = p if p.is_absolute() else root / p
    if check and not full.is_file():
        raise SceneFolderError(_unreadable(where, name, full, root, "image" if name == "image" else "depth map (.npy)"))
    return full


def load_scene_folder(path: str | os.PathLike[str], *, check_files: bool = True,
                      allow_outside: bool = False) -> SceneFolder:
    """Load and validate a scene folder (the folder, or its ``scene.json``).

    ``check_files``: require every referenced image / depth file to exist and read each image's
    size from its header (size guards, plausible ``K``, one size per tuple). Pixels are not
    decoded; :meth:`SceneFolder.verify` does that. ``allow_outside``: accept image / depth paths
    that leave the folder (absolute, ``..``, symbolic links out of it).
    """
    p = Path(path)
    if p.is_dir():
        root, js = p, p / SCENE_FILE
    else:
        root, js = p.parent, p
    if not js.is_file():
        raise SceneFolderError(f"{js}: file not found")
    lim = current_limits()
    if js.stat().st_size > lim.max_json_bytes:
        raise SizeLimitError(f"{js}: {js.stat().st_size} bytes, above the limit of {lim.max_json_bytes} "
                             "(GEOCOND_MAX_JSON_BYTES)")
    try:
        doc = json.loads(js.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SceneFolderError(f"{js}: not valid JSON ({e})") from None
    except RecursionError:
        raise SceneFolderError(f"{js}: not valid scene JSON (nested too deeply)") from None
    if not isinstance(doc, dict):
        raise SceneFolderError(f"{js}: top level must be an object")
    frames_doc = doc.get("frames")
    if not isinstance(frames_doc, list) or not frames_doc:
        raise SceneFolderError(f"{js}: frames: expected a non-empty list")
    if len(frames_doc) > lim.max_frames:
        raise SizeLimitError(f"{js}: frames: {len(frames_doc)} frames, above the limit of {lim.max_frames} "
                             "(GEOCOND_MAX_FRAMES)")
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
        image = _resolve(root, fd["image"], where, "image", check_files, allow_outside)
        size = image_size(image, where, root, lim) if check_files else None
        K = _matrix(fd["K"], (3, 3), where, "K")
        _check_K(K, where, size)
        T = None
        if fd.get("cam_from_world") is not None:
            T = _matrix(fd["cam_from_world"], (4, 4), where, "cam_from_world")
            _check_pose(T, where)
        depth = None
        if fd.get("depth") is not None:
            depth = _resolve(root, fd["depth"], where, "depth", check_files, allow_outside)
        frames.append(FrameRecord(fid, image, K, T, depth, size))
    tuples = None
    if doc.get("tuples") is not None:
        td = doc["tuples"]
        if not isinstance(td, list):
            raise SceneFolderError(f"{js}: tuples: expected a list of lists of frame ids")
        if not td:
            raise SceneFolderError(f"{js}: tuples: empty list (leave the key out for sliding windows)")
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
    groups = [list(t) for t in tuples] if tuples is not None else [list(seen)]
    for k, group in enumerate(groups):
        sizes = [frames[seen[fid]].size for fid in group]
        if sizes and sizes[0] is not None and any(sz != sizes[0] for sz in sizes):
            j = next(i for i, sz in enumerate(sizes) if sz != sizes[0])
            a, b = frames[seen[group[0]]], frames[seen[group[j]]]
            what = f"tuples[{k}]" if tuples is not None else "frames (no tuples given: all frames form windows)"
            raise SceneFolderError(f"{js}: {what}: mixed image sizes: {a.image.name} is "
                                   f"{sizes[0][0]}x{sizes[0][1]}, {b.image.name} is {sizes[j][0]}x{sizes[j][1]} "
                                   "(one backbone pass needs one size)")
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


def _encode_png(img: np.ndarray, where: str) -> bytes:
    img = np.asarray(img)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"{where}: expected (H, W, 3) uint8 RGB, got {img.dtype} {img.shape}")
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    if not ok:
        raise OSError(f"{where}: cannot encode the image as PNG")
    return buf.tobytes()


def _encode_npy(d: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, np.asarray(d, np.float32), allow_pickle=False)
    return buf.getvalue()


class SceneFolderWriter:
    """Writes a scene folder one frame at a time (nothing but the current frame in memory).

    ``with SceneFolderWriter(path, overwrite=...) as w: w.add(image, K, T, depth)`` then
    ``w.close(tuples=..., meta=...)`` (or leaving the block) writes ``scene.json`` last. The
    folder is checked first (:func:`geocond_core.safe_io.prepare_output_dir`: no symbolic link
    inside, writable), and every file is written through a temporary file and a rename, so a
    link planted at an output path is replaced, never followed. Frame ``i`` is
    ``images/NNNNNN.png`` (and ``depth/NNNNNN.npy``); ids default to ``0..N-1``.
    """

    def __init__(self, path: str | os.PathLike[str], *, overwrite: bool = False) -> None:
        from geocond_core.safe_io import prepare_output_dir

        self.root = Path(path)
        if (self.root / SCENE_FILE).exists() and not overwrite:
            raise FileExistsError(f"{self.root / SCENE_FILE}: exists (pass overwrite=True)")
        prepare_output_dir(self.root)
        self.frames: list[dict[str, Any]] = []
        self._dirs: set[str] = set()
        self.closed = False

    def _dir(self, name: str) -> None:
        if name not in self._dirs:
            from geocond_core.safe_io import prepare_output_dir

            prepare_output_dir(self.root / name)
            self._dirs.add(name)

    def add(self, image: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray | None = None,
            depth: np.ndarray | None = None, frame_id: FrameId | None = None) -> None:
        """Write one frame: ``image`` (H, W, 3) uint8 RGB, ``K`` (3, 3), optional (4, 4) pose and
        (H, W) depth."""
        from geocond_core.safe_io import write_bytes

        i = len(self.frames)
        K = np.asarray(K, np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"K: expected (3, 3), got {K.shape}")
        self._dir("images")
        rel = f"images/{i:06d}.png"
        data = _encode_png(image, f"images[{i}]")
        fd: dict[str, Any] = {"id": i if frame_id is None else frame_id, "image": rel, "K": K}
        if cam_from_world is not None:
            T = np.asarray(cam_from_world, np.float64)
            if T.shape != (4, 4):
                raise ValueError(f"cam_from_world[{i}]: expected (4, 4), got {T.shape}")
            fd["cam_from_world"] = T
        depth_data = None
        if depth is not None:
            d = np.asarray(depth, np.float32)
            if d.shape != np.asarray(image).shape[:2]:
                raise ValueError(f"depth[{i}]: shape {d.shape} differs from the image's {np.asarray(image).shape[:2]}")
            depth_data = _encode_npy(d)
        write_bytes(self.root / rel, data)
        if depth_data is not None:
            self._dir("depth")
            drel = f"depth/{i:06d}.npy"
            write_bytes(self.root / drel, depth_data)
            fd["depth"] = drel
        self.frames.append(fd)

    def close(self, tuples: Sequence[Sequence[FrameId]] | None = None,
              meta: dict[str, Any] | None = None) -> SceneFolder:
        """Write ``scene.json`` (one frame per line) and return the folder loaded back."""
        from geocond_core.safe_io import write_text

        if not self.frames:
            raise ValueError("images: need at least one image")
        doc: dict[str, Any] = {"frames": self.frames}
        if tuples is not None:
            doc["tuples"] = [list(t) for t in tuples]
        if meta:
            doc["meta"] = meta
        doc = _jsonable(doc)
        n = len(doc["frames"])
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
        write_text(self.root / SCENE_FILE, "\n".join(lines) + "\n")
        self.closed = True
        return load_scene_folder(self.root)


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
    folder that already has a ``scene.json`` unless ``overwrite``, and one holding a symbolic
    link (:class:`SceneFolderWriter`).
    """
    n = len(images)
    if n < 1:
        raise ValueError("images: need at least one image")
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
    writer = SceneFolderWriter(path, overwrite=overwrite)
    for i in range(n):
        writer.add(images[i], Ks[i], None if cam_from_world is None else cam_from_world[i],
                   None if depth is None else depth[i], ids[i])
    return writer.close(tuples=tuples, meta=meta)
