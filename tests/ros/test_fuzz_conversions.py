"""Fuzzing of every message -> core conversion (issue 9): whatever a topic or a bag delivers, the
only exception that escapes is a :class:`~geocond_ros.conversions.MessageError` (a ``ValueError``)
whose text starts with the offending field's path; what is accepted satisfies the core's
invariants, and an rclpy message and its rosbags-deserialised twin give the same outcome.

Hypothesis is seeded (``derandomize=True``) and bounded (``max_examples``), so the runs are
reproducible and take a few seconds. Each strategy starts from a *valid* message and applies a
few random mutations (wrong lengths, S mismatches between fields, NaN / Inf / negative values,
zero or negative focal lengths, non-unit quaternions, duplicate or out-of-range frame ids,
unknown encodings, huge dimensions), so both the accepting and every rejecting path run.
"""

from __future__ import annotations

import array
import re

import numpy as np
import pytest
from geometry_msgs.msg import Pose, Transform
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import CameraInfo, Image

from geocond_core.geometry import so3_exp
from geocond_core.prediction import Prediction
from geocond_ros import conversions as cv
from geocond_ros.conversions import MessageError
from geocond_ros.edges import edges_from_message
from geocond_ros.typestore import project_typestore
from msg_defs.msg import BackboneOutput, EdgeReliability, EdgeReliabilityArray, ImageBatch

FUZZ = settings(derandomize=True, max_examples=300, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
FIELD = re.compile(r"^(?P<root>[A-Za-z_]\w*)(?:\.\w+|\[\d+\])*: ")
STORE = project_typestore()
K0 = np.array([[40.0, 0.0, 2.5], [0.0, 41.0, 2.0], [0.0, 0.0, 1.0]])

#: float values that break things: NaN, infinities, zeros, negatives, huge, tiny, subnormal
NASTY = st.sampled_from([np.nan, np.inf, -np.inf, 0.0, -0.0, -1.0, 1e-300, 5e-324, 1e300, -1e300, 3.4e38, 1e-45])
ANY_FLOAT = st.one_of(NASTY, st.floats(allow_nan=True, allow_infinity=True, width=64))
SMALL_OR_HUGE = st.one_of(st.integers(0, 12), st.sampled_from([8192, 8193, 2**16, 2**31 - 1, 2**32 - 1]))
FRAME_ID = st.one_of(st.integers(0, 6), st.sampled_from([2**63 - 1, 2**63, 2**64 - 1]))


def outcome(fn, *args, root: str, **kw):
    """``fn(*args, **kw)``; a raised exception must be a MessageError naming a field under ``root``.

    Returns ``("ok", result)`` or ``("error", message)``.
    """
    try:
        result = fn(*args, **kw)
        event(f"{fn.__name__}: accepted")
        return "ok", result
    except MessageError as exc:
        text = str(exc)
        event(f"{fn.__name__}: rejected {FIELD.match(text).group(0) if FIELD.match(text) else text[:20]}")
        m = FIELD.match(text)
        assert m is not None and m.group("root") == root, f"error does not start with a {root} field path: {text!r}"
        return "error", text
    # any other exception type propagates and fails the test


def twin(msg, msgtype: str):
    """The rosbags-deserialised copy of an rclpy message (numpy array fields, other classes).

    ``None`` when rosbags cannot read Fast CDR's bytes: it does not align an *empty* 8-byte
    sequence (e.g. ``frame_ids = []``) as Fast CDR does; such messages are invalid anyway."""
    from rosbags.serde import SerdeError

    try:
        return STORE.deserialize_cdr(serialize_message(msg), msgtype)
    except SerdeError:
        return None


def same_outcome(a, b_fn) -> None:
    """``a`` (the rclpy message's outcome) equals ``b_fn()`` (the rosbags twin's), or the twin is
    unreadable and ``a`` a rejection."""
    b = b_fn()
    if b is None:
        assert a[0] == "error", a
        return
    assert a[0] == b[0], (a, b)
    if a[0] == "error":
        assert a[1] == b[1]


def twin_outcome(fn, msg, msgtype: str, **kw):
    """A thunk: the outcome of ``fn`` on the rosbags twin of ``msg`` (``None`` if it has none)."""
    def run():
        t = twin(msg, msgtype)
        return None if t is None else outcome(fn, t, **kw)
    return run


# --------------------------------------------------------------------------- images
@st.composite
def raw_images(draw):
    """An Image whose geometry, encoding and bytes may disagree in every way."""
    enc = draw(st.sampled_from(["rgb8", "bgr8", "rgba8", "bgra8", "mono8", "32FC1", "16UC1", "yuv422", "", "RGB8",
                                "rgb8 "]))
    bpp = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "32FC1": 4}.get(enc, 2)
    consistent = draw(st.booleans())
    if consistent:
        H, W = draw(st.integers(1, 6)), draw(st.integers(1, 6))
        step = W * bpp + draw(st.integers(0, 3))
    else:
        H, W = draw(SMALL_OR_HUGE), draw(SMALL_OR_HUGE)
        step = draw(st.one_of(st.integers(0, 40), st.sampled_from([2**32 - 1, W * bpp, max(W * bpp - 1, 0)])))
    n = H * step if consistent and H * step <= 4096 else draw(st.integers(0, 256))
    n += draw(st.sampled_from([0, 0, 0, -1, 1]))
    n = max(n, 0)
    if enc == "32FC1":
        vals = draw(st.lists(ANY_FLOAT, min_size=(n + 3) // 4, max_size=(n + 3) // 4))
        with np.errstate(over="ignore"):
            data = np.array(vals, np.float64).astype("<f4").tobytes()[:n]  # huge finite -> inf
    else:
        data = draw(st.binary(min_size=n, max_size=n))
    m = Image(height=H, width=W, encoding=enc, step=step, is_bigendian=draw(st.sampled_from([0, 1, 255])))
    m.data = array.array("B", data)
    return m


@FUZZ
@given(raw_images(), st.booleans())
def test_image_to_array_raises_only_message_errors(msg, allow_nonfinite):
    res = outcome(cv.image_to_array, msg, name="Img", allow_nonfinite=allow_nonfinite, root="Img")
    same_outcome(res, twin_outcome(cv.image_to_array, msg, "sensor_msgs/msg/Image", name="Img",
                                   allow_nonfinite=allow_nonfinite, root="Img"))
    if res[0] == "ok":
        a = res[1]
        assert msg.encoding in cv._ENCODINGS and 1 <= msg.height <= cv.MAX_IMAGE_DIM and 1 <= msg.width <= cv.MAX_IMAGE_DIM
        if msg.encoding == "32FC1":
            assert a.shape == (msg.height, msg.width) and a.dtype == np.float32
            assert allow_nonfinite or np.isfinite(a).all()
        else:
            assert a.shape == (msg.height, msg.width, 3) and a.dtype == np.uint8
        assert a.flags.owndata or a.base is not None and a.flags.c_contiguous


# --------------------------------------------------------------------------- intrinsics
@FUZZ
@given(st.lists(st.one_of(ANY_FLOAT, st.floats(-2.0, 2.0)), min_size=9, max_size=9), st.data())
def test_camera_info_to_K_accepts_only_pinhole_matrices(values, data):
    k = np.array(values)
    if data.draw(st.booleans()):  # mostly plausible: a pinhole with one or two entries spoiled
        k = K0.reshape(-1).copy()
        for idx in data.draw(st.lists(st.integers(0, 8), min_size=1, max_size=2)):
            k[idx] = data.draw(ANY_FLOAT)
    msg = CameraInfo(width=5, height=4)
    msg.k = k
    res = outcome(cv.camera_info_to_K, msg, name="Cam", root="Cam")
    same_outcome(res, twin_outcome(cv.camera_info_to_K, msg, "sensor_msgs/msg/CameraInfo", name="Cam", root="Cam"))
    if res[0] == "ok":
        K = res[1]
        assert K.shape == (3, 3) and np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0
        assert np.abs(K[2] - [0.0, 0.0, 1.0]).max() <= 1e-9  # the documented tolerance


# --------------------------------------------------------------------------- poses
def _rigid(T: np.ndarray) -> bool:
    R = T[:3, :3]
    return (T.shape == (4, 4) and np.isfinite(T).all() and np.array_equal(T[3], [0.0, 0.0, 0.0, 1.0])
            and np.linalg.norm(R.T @ R - np.eye(3)) < 1e-9 and np.linalg.det(R) > 0)


@st.composite
def quaternions(draw):
    """Unit, nearly unit (scaled by 1 +- eps around the 1e-3 tolerance) or arbitrary (x, y, z, w)."""
    kind = draw(st.sampled_from(["unit", "scaled", "spoiled", "any"]))
    q = np.array(draw(st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4)))
    if not np.linalg.norm(q) > 1e-6:
        q = np.array([0.0, 0.0, 0.0, 1.0])
    q = q / np.linalg.norm(q)
    if kind == "scaled":
        q = q * (1.0 + draw(st.sampled_from([-2e-3, -1.001e-3, -9.99e-4, -1e-6, 1e-6, 9.99e-4, 1.001e-3, 1e-2, 1.0])))
    elif kind == "spoiled":
        q[draw(st.integers(0, 3))] = draw(ANY_FLOAT)
    elif kind == "any":
        q = np.array(draw(st.lists(ANY_FLOAT, min_size=4, max_size=4)))
    return q


def _pose(q, t) -> Pose:
    p = Pose()
    p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = map(float, q)
    p.position.x, p.position.y, p.position.z = map(float, t)
    return p


TRANSLATION = st.lists(st.one_of(st.floats(-100.0, 100.0), NASTY), min_size=3, max_size=3)


@FUZZ
@given(st.lists(st.tuples(quaternions(), TRANSLATION), min_size=0, max_size=4))
def test_pose_and_transform_readers_accept_only_rigid_transforms(items):
    poses = [_pose(q, t) for q, t in items]
    singles = []
    for k, p in enumerate(poses):
        res = outcome(cv.pose_to_matrix, p, name=f"P{k}", root=f"P{k}")
        same_outcome(res, twin_outcome(cv.pose_to_matrix, p, "geometry_msgs/msg/Pose", name=f"P{k}", root=f"P{k}"))
        tf = Transform()
        tf.rotation = p.orientation
        tf.translation.x, tf.translation.y, tf.translation.z = p.position.x, p.position.y, p.position.z
        res_t = outcome(cv.transform_to_matrix, tf, name="Tf", root="Tf")
        assert res_t[0] == res[0]
        if res[0] == "ok":
            assert _rigid(res[1]) and np.array_equal(res[1], res_t[1])
        singles.append(res)
    batch = outcome(cv.poses_to_matrices, poses, name="Poses", root="Poses")
    if batch[0] == "ok":  # vectorised reader == one by one, bit for bit
        assert all(s[0] == "ok" for s in singles)
        assert batch[1].shape == (len(poses), 4, 4)
        for T, s in zip(batch[1], singles):
            assert np.array_equal(T, s[1])
    else:
        assert any(s[0] == "error" for s in singles)


@FUZZ
@given(st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
       st.sampled_from([0.0, 1e-7, 3e-5, 1e-4, 1e-3, 0.1]), st.integers(0, 1 << 30), st.booleans(),
       st.lists(st.tuples(st.integers(0, 15), ANY_FLOAT), max_size=2), st.sampled_from([(4, 4), (3, 4), (3, 3), (4,)]))
def test_matrix_writers_refuse_non_orthonormal_rotations(w, eps, seed, reflect, spoil, shape):
    T = np.eye(4)
    T[:3, :3] = so3_exp(np.array(w)) @ (np.diag([1.0, 1.0, -1.0]) if reflect else np.eye(3))
    T[:3, :3] += eps * np.random.default_rng(seed).normal(size=(3, 3))
    T[:3, 3] = [1.0, -2.0, 0.5]
    for idx, v in spoil:
        T.reshape(-1)[idx] = v
    M = T[:shape[0], :shape[1]] if len(shape) == 2 else T[0]
    res = outcome(cv.matrix_to_pose, M, name="M", root="M")
    assert outcome(cv.matrix_to_transform, M, name="M", root="M")[0] == res[0]
    batch = outcome(cv.matrices_to_poses, M[None], name="Ms", root="Ms")
    assert batch[0] == res[0]
    if res[0] == "ok":
        R = M[:3, :3]
        assert np.linalg.norm(R.T @ R - np.eye(3)) <= cv.ROTATION_TOL and np.linalg.det(R) > 0
        back = cv.pose_to_matrix(res[1])  # a written pose reads back as a proper rotation
        assert _rigid(back) and np.abs(back[:3, :3] - R).max() < 1e-3


# --------------------------------------------------------------------------- ImageBatch
def _spoil_image(draw, im) -> None:
    field = draw(st.sampled_from(["encoding", "height", "width", "step", "data"]))
    if field == "encoding":
        im.encoding = draw(st.sampled_from(["32FC1", "16UC1", "yuv422", "", "BGR8", "rgba8", "mono8"]))
    elif field in ("height", "width", "step"):
        setattr(im, field, draw(SMALL_OR_HUGE))
    else:
        n = len(im.data)
        im.data = array.array("B", bytes(draw(st.sampled_from([0, max(n - 1, 0), n + 1, 2 * n]))))


def _mutate_batch(draw, msg) -> None:
    what = draw(st.sampled_from(["frame_ids", "drop_image", "add_image", "image", "camera_info", "k", "ci_size",
                                 "batch_id"]))
    imgs, infos = list(msg.images), list(msg.camera_info)
    if what == "frame_ids":
        msg.frame_ids = array.array("Q", draw(st.lists(FRAME_ID, min_size=0, max_size=5)))
    elif what == "drop_image" and imgs:
        del imgs[draw(st.integers(0, len(imgs) - 1))]
        msg.images = imgs
    elif what == "add_image":
        H, W = draw(st.integers(1, 5)), draw(st.integers(1, 5))
        msg.images = imgs + [cv.array_to_image(np.zeros((H, W, 3), np.uint8), "rgb8")]
    elif what == "image" and imgs:
        _spoil_image(draw, imgs[draw(st.integers(0, len(imgs) - 1))])
        msg.images = imgs
    elif what == "camera_info":
        msg.camera_info = infos[: draw(st.integers(0, max(len(infos) - 1, 0)))] if infos else \
            [cv.K_to_camera_info(K0, 5, 4)] * draw(st.integers(1, 4))
    elif what == "k" and infos:
        ci = infos[draw(st.integers(0, len(infos) - 1))]
        k = np.array(ci.k)
        k[draw(st.integers(0, 8))] = draw(ANY_FLOAT)
        ci.k = k
        msg.camera_info = infos
    elif what == "ci_size" and infos:
        ci = infos[draw(st.integers(0, len(infos) - 1))]
        ci.width, ci.height = draw(st.sampled_from([(0, 0), (5, 4), (4, 5), (8192, 8192), (1, 1)]))
        msg.camera_info = infos
    elif what == "batch_id":
        msg.batch_id = draw(st.sampled_from([0, 2**63, 2**64 - 1]))


@st.composite
def image_batches(draw):
    S = draw(st.integers(2, 4))
    rng = np.random.default_rng(draw(st.integers(0, 1000)))
    imgs = [rng.integers(0, 256, (4, 5, 3), dtype=np.uint8) for _ in range(S)]
    msg = cv.make_image_batch(draw(st.integers(0, 10)), list(range(10, 10 + S)), imgs,
                              K0 if draw(st.booleans()) else None, encoding=draw(st.sampled_from(["rgb8", "bgr8"])))
    for _ in range(draw(st.integers(0, 3))):
        _mutate_batch(draw, msg)
    return msg


@FUZZ
@given(image_batches())
def test_image_batch_to_arrays_raises_only_message_errors(msg):
    res = outcome(cv.image_batch_to_arrays, msg, name="Batch", root="Batch")
    same_outcome(res, twin_outcome(cv.image_batch_to_arrays, msg, "msg_defs/msg/ImageBatch", name="Batch",
                                   root="Batch"))
    if res[0] == "ok":
        fid, images, K = res[1]
        S = len(fid)
        assert S >= 2 and fid.dtype == np.int64 and len(np.unique(fid)) == S and (fid >= 0).all()
        assert len(images) == S and len({a.shape for a in images}) == 1
        assert all(a.dtype == np.uint8 and a.ndim == 3 and a.shape[2] == 3 for a in images)
        if K is not None:
            assert K.shape == (S, 3, 3) and np.isfinite(K).all() and (K[:, 0, 0] > 0).all() and (K[:, 1, 1] > 0).all()


# --------------------------------------------------------------------------- BackboneOutput
def _prediction(rng, S: int, L: int, lost: int | None) -> Prediction:
    E = np.tile(np.eye(4), (S, 1, 1))
    E[:, :3, :3] = so3_exp(rng.normal(size=(S, 3)) * 0.3)
    E[:, :3, 3] = rng.normal(size=(S, 3))
    its = np.stack([E + 0.0 for _ in range(L - 1)] + [E])
    if L > 1:
        its[0, :, :3, 3] += 0.1
    D = rng.uniform(0.5, 5.0, (S, 4, 5)).astype(np.float32)
    D[:, 0, 0] = 0.0  # one invalid pixel per frame
    return Prediction.from_arrays(E, K0, D, confidence=rng.uniform(0, 1, (S, 4, 5)), frame_ids=np.arange(S) * 3 + 1,
                                  iterations=its, lost=None if lost is None else np.arange(S) == lost,
                                  pair_stats={"inlier_ratio": rng.uniform(size=(S, S))})


def _float_image(draw, H: int, W: int) -> Image:
    a = np.ones((H, W), np.float32)
    for _ in range(draw(st.integers(1, 3))):
        a[draw(st.integers(0, H - 1)), draw(st.integers(0, W - 1))] = draw(
            st.sampled_from([np.nan, np.inf, -np.inf, -1.0, -1e-30, 0.0, 2.0, 1e38]))
    return cv.array_to_image(a, "32FC1", allow_nonfinite=True)


def _spoil_pose(draw, poses: list) -> None:
    p = poses[draw(st.integers(0, len(poses) - 1))]
    if draw(st.booleans()):
        q = draw(quaternions())
        p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = map(float, q)
    else:
        setattr(p.position, draw(st.sampled_from("xyz")), float(draw(ANY_FLOAT)))


def _mutate_output(draw, m) -> None:  # noqa: C901 - one branch per field
    S = len(m.frame_ids)
    what = draw(st.sampled_from(["frame_ids", "cam_len", "cam_pose", "intr_len", "intr_val", "focal", "depth",
                                 "depth_size", "depth_enc", "depth_bytes", "conf", "lost_len", "lost_flip",
                                 "it_empty", "it_len", "it_pose", "it_last", "ir_len", "ir_val", "name"]))
    cams, its = list(m.cam_from_world), list(m.iterations)
    if what == "frame_ids":
        m.frame_ids = array.array("Q", draw(st.lists(FRAME_ID, min_size=0, max_size=5)))
    elif what == "cam_len":
        m.cam_from_world = cams[:-1] if draw(st.booleans()) else cams + [_pose([0, 0, 0, 1], [0, 0, 0])]
    elif what == "cam_pose":
        _spoil_pose(draw, cams)
        m.cam_from_world = cams
    elif what == "intr_len":
        m.intrinsics = array.array("d", list(m.intrinsics)[: draw(st.integers(0, 9 * S - 1))]
                                   + [1.0] * draw(st.sampled_from([0, 0, 9])))
    elif what == "intr_val":
        v = np.array(m.intrinsics)
        v[draw(st.integers(0, 9 * S - 1))] = draw(ANY_FLOAT)
        m.intrinsics = array.array("d", v.tolist())
    elif what == "focal":  # zero / negative / tiny / huge focal lengths
        v = np.array(m.intrinsics).reshape(S, 3, 3)
        v[draw(st.integers(0, S - 1)), draw(st.sampled_from([0, 1])), draw(st.sampled_from([0, 1]))] = \
            draw(st.sampled_from([0.0, -40.0, 1e-300, 1e300, -0.0]))
        m.intrinsics = array.array("d", v.reshape(-1).tolist())
    elif what in ("depth", "conf"):
        imgs = list(m.depth if what == "depth" else m.confidence)
        imgs[draw(st.integers(0, S - 1))] = _float_image(draw, 4, 5)
        setattr(m, "depth" if what == "depth" else "confidence", imgs)
    elif what == "depth_size":
        imgs = list(m.depth if draw(st.booleans()) else m.confidence)
        imgs[draw(st.integers(0, S - 1))] = cv.array_to_image(np.ones(draw(st.sampled_from([(5, 4), (4, 6), (1, 1)])),
                                                                        np.float32), "32FC1")
        if draw(st.booleans()):
            m.depth = imgs
        else:
            m.confidence = imgs
    elif what == "depth_enc":
        m.depth[draw(st.integers(0, S - 1))].encoding = draw(st.sampled_from(["16UC1", "mono8", "32FC2", ""]))
    elif what == "depth_bytes":
        _spoil_image(draw, m.depth[draw(st.integers(0, S - 1))])
    elif what == "lost_len":
        m.lost = [False] * draw(st.sampled_from([0, S - 1, S + 1]))
    elif what == "lost_flip":
        lost = list(m.lost)
        lost[draw(st.integers(0, S - 1))] ^= True
        m.lost = lost
    elif what == "it_empty":
        m.iterations = []
    elif what == "it_len":
        its[draw(st.integers(0, len(its) - 1))].cam_from_world = cams[:-1]
        m.iterations = its
    elif what == "it_pose":
        it = its[draw(st.integers(0, len(its) - 1))]
        ps = list(it.cam_from_world)
        _spoil_pose(draw, ps)
        it.cam_from_world = ps
        m.iterations = its
    elif what == "it_last":
        ps = list(its[-1].cam_from_world)
        ps[draw(st.integers(0, S - 1))].position.x += draw(st.sampled_from([1e-9, 1e-5, 1.0]))
        its[-1].cam_from_world = ps
        m.iterations = its
    elif what == "ir_len":
        m.inlier_ratio = array.array("f", [0.5] * draw(st.sampled_from([1, S, S * S - 1, S * S + 1])))
    elif what == "ir_val":
        v = np.array(m.inlier_ratio, np.float32) if len(m.inlier_ratio) else np.full(S * S, 0.5, np.float32)
        v[draw(st.integers(0, S * S - 1))] = draw(st.sampled_from([np.nan, np.inf, -np.inf, -1.0, 2.0]))
        m.inlier_ratio = array.array("f", v.tolist())
    elif what == "name":
        m.backbone_name = draw(st.sampled_from(["", "x" * 300, "vggt"]))


@st.composite
def backbone_outputs(draw):
    rng = np.random.default_rng(draw(st.integers(0, 1000)))
    S = draw(st.integers(2, 4))
    lost = draw(st.one_of(st.none(), st.integers(0, S - 1)))
    pred = _prediction(rng, S, draw(st.integers(1, 2)), lost)
    m = cv.prediction_to_backbone_output(pred, draw(st.integers(0, 5)))
    m = deserialize_message(serialize_message(m), BackboneOutput)  # plain rclpy fields, as received
    for _ in range(draw(st.integers(0, 3))):
        _mutate_output(draw, m)
    return m


@FUZZ
@given(backbone_outputs())
def test_backbone_output_to_prediction_raises_only_message_errors(msg):
    res = outcome(cv.backbone_output_to_prediction, msg, name="Out", root="Out")
    same_outcome(res, twin_outcome(cv.backbone_output_to_prediction, msg, "msg_defs/msg/BackboneOutput",
                                   name="Out", root="Out"))
    if res[0] == "ok":  # a Prediction validated itself; check the message-level contract on top
        pred = res[1]
        S = len(msg.frame_ids)
        assert pred.S == S == len(msg.cam_from_world) == len(msg.depth) == len(msg.lost)
        assert np.isfinite(pred.depth).all() and (pred.depth >= 0).all()
        assert np.array_equal(pred.valid, pred.depth > 0)
        assert np.isfinite(pred.intrinsics).all() and (pred.intrinsics[:, [0, 1], [0, 1]] > 0).all()
        assert all(_rigid(T) for T in pred.extrinsics)


# --------------------------------------------------------------------------- EdgeReliabilityArray
def _edge(i: int, j: int) -> EdgeReliability:
    e = EdgeReliability(frame_i=i, frame_j=j, uncertainty=0.5, gate=0.3, failure_probability=0.2, weight=0.6,
                        decision=EdgeReliability.KEEP)
    e.ff_j_from_i.rotation.w = 1.0
    e.ff_j_from_i.translation.x = 1.0
    e.refined_j_from_i.rotation.w = 1.0
    e.features = [1.0, 0.5, 0.1, 3.0, 0.0, 0.0, -0.5]
    return e


@st.composite
def edge_arrays(draw):
    n = draw(st.integers(0, 4))
    msg = EdgeReliabilityArray(batch_id=draw(st.integers(0, 3)), model_id="m", failure_threshold_deg=30.0)
    msg.edges = [_edge(k, k + 1) for k in range(n)]
    for _ in range(draw(st.integers(0, 3)) if n else 0):
        e = msg.edges[draw(st.integers(0, n - 1))]
        what = draw(st.sampled_from(["frame_i", "frame_j", "same", "quat", "refined_quat", "translation", "u", "g",
                                     "p", "w", "decision", "features_len", "features_val"]))
        if what in ("frame_i", "frame_j"):
            setattr(e, what, draw(FRAME_ID))
        elif what == "same":
            e.frame_j = e.frame_i
        elif what in ("quat", "refined_quat"):
            tf = e.ff_j_from_i if what == "quat" else e.refined_j_from_i
            tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = map(float, draw(quaternions()))
        elif what == "translation":
            e.ff_j_from_i.translation.z = float(draw(ANY_FLOAT))
        elif what in ("u", "g", "p", "w"):
            v = float(np.float32(draw(st.sampled_from([np.nan, np.inf, -np.inf, -0.5, 0.0, 1.0, 1.5, 1e30]))))
            setattr(e, {"u": "uncertainty", "g": "gate", "p": "failure_probability", "w": "weight"}[what], v)
        elif what == "decision":
            e.decision = draw(st.sampled_from([0, 1, 2, 3, 4, 255]))
        elif what == "features_len":
            e.features = [0.0] * draw(st.sampled_from([0, 6, 8]))
        else:
            f = list(e.features)
            f[draw(st.integers(0, 6))] = float(np.float32(draw(st.sampled_from([np.nan, np.inf, -np.inf]))))
            e.features = f
    return msg


@FUZZ
@given(edge_arrays())
def test_edges_from_message_raises_only_message_errors(msg):
    res = outcome(edges_from_message, msg, name="Edges", root="Edges")
    same_outcome(res, twin_outcome(edges_from_message, msg, "msg_defs/msg/EdgeReliabilityArray", name="Edges",
                                   root="Edges"))
    if res[0] == "ok":
        out, P = res[1], len(msg.edges)
        assert out["frame_ids"].shape == (P, 2) and (out["frame_ids"][:, 0] != out["frame_ids"][:, 1]).all()
        assert out["features"].shape == (P, 7) and np.isfinite(out["features"]).all()
        assert all(_rigid(T) for T in out["T_ff"]) and all(_rigid(T) for T in out["T_refined"])
        assert np.isfinite(out["u"]).all() and ((out["g"] >= 0) & (out["g"] <= 1)).all()
        assert (out["decision"] <= 3).all() and (out["weight"] >= 0).all()


# --------------------------------------------------------------------------- raw CDR
@FUZZ
@given(st.sampled_from([ImageBatch, BackboneOutput, EdgeReliabilityArray]), st.binary(max_size=300),
       st.integers(0, 400), st.booleans())
def test_undecodable_cdr_raises_an_exception_the_nodes_catch(cls, garbage, cut, splice):
    """Garbage bytes, or a valid message cut short or with garbage spliced in: decoding either
    raises (the nodes catch ``Exception`` around it, count and name it) or yields a message the
    conversions above then judge; it never hangs or kills the process."""
    good = serialize_message(_valid_of(cls))
    data = good[:cut] + garbage if splice else garbage
    try:
        msg = deserialize_message(data, cls)
    except Exception:  # noqa: BLE001 - rclpy raises RMWError (or a ValueError/TypeError) for bad CDR
        return
    if cls is EdgeReliabilityArray:
        outcome(edges_from_message, msg, root="EdgeReliabilityArray")
    elif cls is BackboneOutput:
        outcome(cv.backbone_output_to_prediction, msg, root="BackboneOutput")
    else:
        outcome(cv.image_batch_to_arrays, msg, root="ImageBatch")


_VALID: dict[type, object] = {}


def _valid_of(cls):
    if cls not in _VALID:
        rng = np.random.default_rng(0)
        if cls is ImageBatch:
            _VALID[cls] = cv.make_image_batch(1, [1, 2], [np.zeros((4, 5, 3), np.uint8)] * 2, K0)
        elif cls is BackboneOutput:
            _VALID[cls] = cv.prediction_to_backbone_output(_prediction(rng, 2, 2, None), 1)
        else:
            m = EdgeReliabilityArray(batch_id=1)
            m.edges = [_edge(1, 2)]
            _VALID[cls] = m
    return _VALID[cls]


def test_valid_bases_are_accepted():
    """The fuzzers' starting points are valid: the accepting path runs, not only the rejecting one."""
    assert cv.image_batch_to_arrays(_valid_of(ImageBatch))[0].tolist() == [1, 2]
    assert cv.backbone_output_to_prediction(_valid_of(BackboneOutput)).S == 2
    assert edges_from_message(_valid_of(EdgeReliabilityArray))["frame_ids"].tolist() == [[1, 2]]


@pytest.mark.parametrize("field, value, pattern", [
    ("frame_i", 2**63, r"^EdgeReliabilityArray\.edges\[0\]\.frame_i: 9223372036854775808 outside the int64 range"),
    ("frame_j", 1, r"^EdgeReliabilityArray\.edges\[0\]\.frame_j: edge joins frame 1 to itself"),
    ("decision", 7, r"^EdgeReliabilityArray\.edges\[0\]\.decision: 7 is not KEEP/REFINE/PRUNE/REQUEST_VIEWS"),
    ("features", [0.0] * 3, r"^EdgeReliabilityArray\.edges\[0\]\.features: length 3, expected 7"),
    ("uncertainty", float("nan"), r"^EdgeReliabilityArray\.edges\[0\]\.uncertainty: nan is not finite"),
    ("gate", 1.5, r"^EdgeReliabilityArray\.edges\[0\]\.gate: 1.5 is not in \[0, 1\]"),
    ("weight", -0.5, r"^EdgeReliabilityArray\.edges\[0\]\.weight: -0.5 is not finite and >= 0"),
    ("failure_probability", 2.0, r"^EdgeReliabilityArray\.edges\[0\]\.failure_probability: 2.0 is not in \[0, 1\]"),
])
def test_edges_from_message_names_each_field(field, value, pattern):
    m = EdgeReliabilityArray(batch_id=1)
    m.edges = [_edge(1, 2)]
    setattr(m.edges[0], field, value)
    with pytest.raises(MessageError, match=pattern):
        edges_from_message(m)
    m.edges[0] = _edge(1, 2)
    m.edges[0].failure_probability = float("nan")  # an uncalibrated model's edges are read
    assert np.isnan(edges_from_message(m)["p_fail"][0])
