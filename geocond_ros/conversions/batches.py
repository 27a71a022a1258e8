"""Batches: ``msg_defs/ImageBatch`` and ``msg_defs/BackboneOutput`` <-> arrays and ``Prediction``."""

from __future__ import annotations

import array
import math
from typing import Any, Sequence

import numpy as np

from geocond_core.geometry import matrix_to_quat
from geocond_core.prediction import Prediction, PredictionError, certify_depth

from geocond_ros.conversions._base import MessageError, _copy_header, _finite_f64, _int_id, _u8, make_header
from geocond_ros.conversions.images import (_WRITABLE, COLOR_ENCODINGS, K_to_camera_info, _check_image, _image_view, array_to_image,
                     camera_info_to_K, image_to_array)
from geocond_ros.conversions.poses import matrices_to_poses, pose_rows_to_matrices, poses_to_matrices


# --------------------------------------------------------------------------- ImageBatch
def _frame_ids(name: str, ids: Any) -> np.ndarray:
    vals = [_int_id(f"{name}[{k}]", v) for k, v in enumerate(ids)]
    fid = np.asarray(vals, dtype=np.int64).reshape(-1)
    uniq, counts = np.unique(fid, return_counts=True)
    if (counts > 1).any():
        dup = int(uniq[np.argmax(counts > 1)])
        raise MessageError(f"{name}: duplicated frame id {dup} at positions {np.flatnonzero(fid == dup).tolist()}")
    return fid


def image_batch_to_arrays(msg: Any, *, name: str = "ImageBatch", copy: bool = True
                          ) -> tuple[np.ndarray, list[np.ndarray], np.ndarray | None]:
    """``msg_defs/ImageBatch`` -> ``(frame_ids (S,) int64, [S x (H, W, 3) uint8 RGB], K (S, 3, 3) or None)``.

    Checks: ``S >= 2``; ``len(images) == len(frame_ids)``; ``camera_info`` empty or of length S
    (with sizes, when set, equal to the image's); unique frame ids; colour encodings only; all
    images of one size. With ``copy=False`` the images are read-only views of the message's
    buffers where the encoding allows (``rgb8``, ``bgr8``, ``rgba8``, ``bgra8``; ``mono8`` is
    replicated, a copy): the same checks and values without copying the pixels (for a caller
    that may not need them).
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
        if copy:
            a = image_to_array(im, name=field)
        else:
            a = _image_view(im, field, False)
            a.setflags(write=False)  # a view of the message: never written through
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
    depth = _depth_as_sent(pred)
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


def _depth_as_sent(pred: Prediction) -> np.ndarray:
    """The message's depth: float32, 0 where not valid."""
    return np.where(pred.valid, pred.depth, np.float32(0.0)).astype(np.float32)


def _backbone_label(name: Any, version: Any) -> str:
    """``Prediction.backbone`` of a message's backbone name and version: ``"name version"`` when a
    version is set, ``"unknown"`` for an empty name."""
    label = str(name) or "unknown"
    return f"{label} {version}" if str(version) else label


def as_transmitted(pred: Prediction, *, backbone_version: str = "") -> Prediction:
    """The ``Prediction`` a subscriber reads from :func:`prediction_to_backbone_output` ``(pred)``:
    :func:`backbone_output_to_prediction` of that message, bit for bit, without building it (the
    assessor's answer then equals the predictor's on the published message). Poses go through their
    quaternions, depth is 0 where not valid, ``inlier_ratio`` becomes float32, other pair stats and
    tokens are dropped, ``backbone`` is ``"name version"`` when a version is given. (The writer's
    pose checks always pass: a ``Prediction``'s poses are rigid at the same tolerance.)"""
    if not isinstance(pred, Prediction):
        raise MessageError(f"pred: expected a Prediction, got {type(pred).__name__}")
    S = pred.S
    M = np.concatenate([pred.extrinsics, pred.iterations.reshape(-1, 4, 4)])
    qp = np.concatenate([matrix_to_quat(M[:, :3, :3]), M[:, :3, 3]], axis=1)  # the Pose fields, as written
    all_T = pose_rows_to_matrices(qp)
    stats = {}
    if "inlier_ratio" in pred.pair_stats:
        stats["inlier_ratio"] = np.asarray(pred.pair_stats["inlier_ratio"], dtype="<f4").astype(np.float64)
    depth = _frozen(_depth_as_sent(pred))
    backbone = _backbone_label(pred.backbone, backbone_version)
    return Prediction(frame_ids=pred.frame_ids, extrinsics=all_T[:S], intrinsics=pred.intrinsics, depth=depth,
                      confidence=pred.confidence, valid=pred.valid, iterations=all_T[S:].reshape(-1, S, 4, 4),
                      lost=pred.lost, backbone=backbone, pair_stats=stats)


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def _bytes_base(a: np.ndarray) -> bytes | None:
    """The ``bytes`` object a numpy view ultimately reads (through views and a memoryview), or None."""
    obj: Any = a
    while isinstance(obj, np.ndarray):
        obj = obj.base
    if isinstance(obj, memoryview):
        obj = obj.obj
    return obj if type(obj) is bytes else None


def _stack_view(imgs: Sequence[Any], S: int) -> np.ndarray | None:
    """A read-only ``(S, H, W)`` float32 view of ``S`` ``32FC1`` images, without a copy, when they lie
    in one received ``bytes`` buffer as the decoder leaves them: little-endian, unpadded rows
    (``step == 4 W``), one size, 4-byte aligned and equally spaced (the image records of one
    message, of one size and frame id, are). ``None`` otherwise: the caller copies."""
    if len(imgs) != S or not S:
        return None
    H, W = int(imgs[0].height), int(imgs[0].width)
    n = 4 * H * W
    if H <= 0 or W <= 0:
        return None
    ptrs = []
    base = None
    for im in imgs:
        d = im.data
        if (str(im.encoding) != "32FC1" or int(im.is_bigendian) or int(im.step) != 4 * W or int(im.height) != H
                or int(im.width) != W or not isinstance(d, np.ndarray) or d.dtype != np.uint8 or d.ndim != 1
                or d.size != n or d.flags.writeable):
            return None
        b = _bytes_base(d)
        if b is None or (base is not None and b is not base):
            return None
        base = b
        ptrs.append(d.__array_interface__["data"][0])
    delta = ptrs[1] - ptrs[0] if S > 1 else n
    if ptrs[0] % 4 or delta < n or delta % 4 or any(p - ptrs[0] != k * delta for k, p in enumerate(ptrs)):
        return None
    start = np.frombuffer(base, np.uint8).__array_interface__["data"][0]
    return np.ndarray((S, H, W), dtype="<f4", buffer=base, offset=ptrs[0] - start, strides=(delta, 4 * W, 4))


def _float_stack(name: str, field: str, imgs: Sequence[Any], S: int, like: np.ndarray | None = None,
                 nonnegative: bool = False, minimum: list[float] | None = None) -> np.ndarray:
    """``S`` ``32FC1`` images ``{name}.{field}[i]`` -> one read-only, aligned ``(S, H, W)`` float32 stack.

    Images decoded from one received buffer (as the nodes and ``geocond eval BAG`` decode) are
    viewed where they lie (:func:`_stack_view`: a view of the immutable ``bytes``, which the
    ``Prediction`` adopts); otherwise each image's bytes are copied once, straight into an owned
    stack (message buffers need not be 4-byte aligned; big-endian data is swapped in place).
    With ``nonnegative``, the values must be finite and ``>= 0`` (depth: 0 marks invalid):
    checked by the stack's min and max (NaN propagates into both), and only a failure looks for
    the first offending frame. All images must have the size of ``imgs[0]`` (or of ``like``,
    named ``depth[0]``). With ``nonnegative`` and a ``minimum`` list, the stack's minimum is
    appended to it (no second pass for the caller).
    """
    out = _stack_view(imgs, S)
    if out is not None and like is not None and out.shape != like.shape:
        out = None  # the copying path names the mismatch
    if out is None:
        out = np.empty((0,), np.float32) if like is None else np.empty_like(like)
        for i, im in enumerate(imgs):
            f = f"{name}.{field}[{i}]"
            if str(im.encoding) != "32FC1":
                raise MessageError(f"{f}.encoding: {im.encoding!r}, expected 32FC1")
            _, H, W, step, _ = _check_image(im, f)
            if out.ndim == 1:
                out = np.empty((S, H, W), np.float32)
            elif (H, W) != out.shape[1:]:
                raise MessageError(f"{f}: 32FC1 image {W}x{H} does not match depth[0] {out.shape[2]}x{out.shape[1]}")
            out[i].view(np.uint8).reshape(H, 4 * W)[:] = _u8(im.data).reshape(H, step)[:, : 4 * W]
            if int(im.is_bigendian):
                out[i].byteswap(inplace=True)
    out = _frozen(out)
    if not nonnegative:
        return out
    lo, hi = out.min(), out.max()  # NaN propagates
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
    backbone = _backbone_label(msg.backbone_name, msg.backbone_version)
    try:
        # the stacks (frozen copies or views of the received bytes) are adopted without a copy;
        # depth is finite and >= 0 (checked above): valid = depth > 0, all True when its minimum is > 0
        valid = _frozen(np.ones(depth.shape, bool) if depth_min[0] > 0 else depth > 0)
        certify_depth(depth, valid)  # so the Prediction does not check the depth a second time
        return Prediction(frame_ids=fid, extrinsics=extr, intrinsics=K, depth=depth,
                          confidence=conf, valid=valid, iterations=its, lost=lost,
                          backbone=backbone, pair_stats=pair_stats)
    except PredictionError as exc:
        raise MessageError(f"{name}: {exc}") from exc
