"""Message <-> core conversions: exact round trips, and every validation error names its field."""

from __future__ import annotations

import array
import math

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Pose, Quaternion, Transform
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import CameraInfo, Image

from geocond_core.geometry import matrix_to_quat, so3_exp
from geocond_core.prediction import Prediction
from geocond_ros import conversions as cv
from geocond_ros.conversions import MessageError
from geocond_ros.typestore import project_typestore
from msg_defs.msg import BackboneOutput, ImageBatch

RNG = np.random.default_rng(7)
K0 = np.array([[400.0, 0.0, 159.5], [0.0, 410.0, 119.5], [0.0, 0.0, 1.0]])


def _se3(rng, n):
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = so3_exp(rng.normal(size=(n, 3)) * 1.5)
    T[:, :3, 3] = rng.normal(size=(n, 3)) * 3.0
    return T


def _raw_image(encoding, h, w, data, step, big=0):
    m = Image(height=h, width=w, encoding=encoding, step=step, is_bigendian=big)
    m.data = array.array("B", bytes(data))
    return m


# --------------------------------------------------------------------------- time
def test_stamps_round_trip_and_range():
    for ns in (0, 1, 999_999_999, 1_700_000_000_123_456_789, -1, -1_500_000_000):
        t = cv.ns_to_stamp(ns)
        assert 0 <= t.nanosec < 1_000_000_000 and cv.stamp_to_ns(t) == ns
    assert cv.ns_to_stamp(-1).sec == -1 and cv.ns_to_stamp(-1).nanosec == 999_999_999
    with pytest.raises(MessageError, match=r"^Time\.sec: "):
        cv.ns_to_stamp(2**31 * 1_000_000_000)
    assert cv.make_header(1_500_000_000, "cam").stamp == Time(sec=1, nanosec=500_000_000)


# --------------------------------------------------------------------------- images
def test_colour_images_round_trip_to_rgb():
    rgb = RNG.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    for enc in ("rgb8", "bgr8"):
        msg = cv.array_to_image(rgb, enc)
        assert (msg.height, msg.width, msg.step, msg.encoding) == (5, 7, 21, enc)
        stored = np.frombuffer(msg.data, np.uint8).reshape(5, 7, 3)
        assert np.array_equal(stored, rgb if enc == "rgb8" else rgb[:, :, ::-1])
        back = cv.image_to_array(deserialize_message(serialize_message(msg), Image))
        assert back.dtype == np.uint8 and np.array_equal(back, rgb)
    gray = RNG.integers(0, 256, (4, 6), dtype=np.uint8)
    m = cv.array_to_image(gray, "mono8")
    out = cv.image_to_array(m)
    assert out.shape == (4, 6, 3) and all(np.array_equal(out[..., c], gray) for c in range(3))
    assert np.array_equal(np.frombuffer(cv.array_to_image(out, "mono8").data, np.uint8), gray.ravel())
    # 4-channel encodings drop alpha; row padding (step > width * bpp) is honoured
    rgba = RNG.integers(0, 256, (3, 4, 4), dtype=np.uint8)
    padded = np.concatenate([rgba.reshape(3, 16), np.full((3, 5), 255, np.uint8)], axis=1)
    assert np.array_equal(cv.image_to_array(_raw_image("rgba8", 3, 4, padded.tobytes(), 21)), rgba[..., :3])
    assert np.array_equal(cv.image_to_array(_raw_image("bgra8", 3, 4, padded.tobytes(), 21)), rgba[..., 2::-1])


def test_float_images_round_trip_and_endianness():
    d = RNG.uniform(0.1, 9.0, (6, 5)).astype(np.float32)
    msg = cv.array_to_image(d, "32FC1")
    assert msg.step == 20 and msg.is_bigendian == 0
    back = cv.image_to_array(deserialize_message(serialize_message(msg), Image))
    assert back.dtype == np.float32 and np.array_equal(back, d)
    big = _raw_image("32FC1", 6, 5, d.astype(">f4").tobytes(), 20, big=1)
    assert np.array_equal(cv.image_to_array(big), d)
    # a rosbags-deserialised message (numpy fields) reads the same
    ro = project_typestore().deserialize_cdr(serialize_message(msg), "sensor_msgs/msg/Image")
    assert np.array_equal(cv.image_to_array(ro), d)
    nan = d.copy()
    nan[2, 3] = np.nan
    assert np.isnan(cv.image_to_array(cv.array_to_image(nan, "32FC1", allow_nonfinite=True),
                                      allow_nonfinite=True)[2, 3])


@pytest.mark.parametrize("kwargs, pattern", [
    (dict(encoding="yuv422", h=2, w=2, data=bytes(8), step=4), r"^Image\.encoding: unknown encoding 'yuv422'"),
    (dict(encoding="rgb8", h=0, w=2, data=b"", step=6), r"^Image\.height: empty image"),
    (dict(encoding="mono8", h=1, w=9000, data=bytes(9000), step=9000), r"^Image\.width: 9000 exceeds .* 8192"),
    (dict(encoding="rgb8", h=2, w=4, data=bytes(20), step=10), r"^Image\.step: 10 is smaller than .* = 12"),
    (dict(encoding="rgb8", h=2, w=4, data=bytes(23), step=12), r"^Image\.data: 23 bytes, expected .* = 24"),
])
def test_image_validation_names_the_field(kwargs, pattern):
    with pytest.raises(MessageError, match=pattern):
        cv.image_to_array(_raw_image(**kwargs))


def test_image_validation_non_finite_and_writer_checks():
    d = np.ones((3, 4), np.float32)
    d[1, 2] = np.inf
    raw = _raw_image("32FC1", 3, 4, d.tobytes(), 16)
    with pytest.raises(MessageError, match=r"^depth\.data: 1 non-finite 32FC1 values \(first at row 1, col 2\)"):
        cv.image_to_array(raw, name="depth")
    with pytest.raises(MessageError, match=r"^img: non-finite 32FC1 value at row 1, col 2"):
        cv.array_to_image(d, "32FC1", name="img")
    with pytest.raises(MessageError, match=r"^img: rgb8 needs dtype uint8, got float32"):
        cv.array_to_image(d, "rgb8", name="img")
    with pytest.raises(MessageError, match=r"^img: rgb8 needs shape \(H, W, 3\) RGB, got \(3, 4\)"):
        cv.array_to_image(np.ones((3, 4), np.uint8), "rgb8", name="img")
    with pytest.raises(MessageError, match=r"^img: mono8 from \(H, W, 3\) needs equal channels"):
        cv.array_to_image(RNG.integers(0, 256, (2, 2, 3), dtype=np.uint8) | np.array([0, 1, 2], np.uint8),
                          "mono8", name="img")
    with pytest.raises(MessageError, match=r"^img: cannot write encoding 'rgba8'"):
        cv.array_to_image(np.zeros((2, 2, 3), np.uint8), "rgba8", name="img")
    with pytest.raises(MessageError, match=r"^img: image size 9000x1 .* outside 1\.\.8192"):
        cv.array_to_image(np.zeros((1, 9000), np.uint8), "mono8", name="img")


# --------------------------------------------------------------------------- intrinsics
def test_camera_info_round_trip_and_checks():
    ci = cv.K_to_camera_info(K0, 320, 240, cv.make_header(5, "cam"))
    ci = deserialize_message(serialize_message(ci), CameraInfo)
    assert np.array_equal(cv.camera_info_to_K(ci), K0)
    assert (ci.width, ci.height, ci.distortion_model, list(ci.d)) == (320, 240, "plumb_bob", [0.0] * 5)
    assert np.array_equal(np.asarray(ci.p).reshape(3, 4)[:, :3], K0)
    assert np.array_equal(np.asarray(ci.r), np.eye(3).ravel())
    bad = CameraInfo()
    with pytest.raises(MessageError, match=r"^CameraInfo\.k: all zeros \(uncalibrated camera\)"):
        cv.camera_info_to_K(bad)
    bad.k = np.array([400.0, 0, 10, 0, -4, 10, 0, 0, 1])
    with pytest.raises(MessageError, match=r"^cam\.k: focal lengths must be > 0, got fx=400, fy=-4"):
        cv.camera_info_to_K(bad, name="cam")
    bad.k = np.array([400.0, 0, 10, 0, 400, 10, 0, 1, 1])
    with pytest.raises(MessageError, match=r"^CameraInfo\.k: last row must be \(0, 0, 1\)"):
        cv.camera_info_to_K(bad)
    bad.k = np.array([np.nan, 0, 10, 0, 400, 10, 0, 0, 1])
    with pytest.raises(MessageError, match=r"^CameraInfo\.k: non-finite value at index \[0\]"):
        cv.camera_info_to_K(bad)
    with pytest.raises(MessageError, match=r"^K: not a pinhole matrix"):
        cv.K_to_camera_info(-K0, 320, 240)


# --------------------------------------------------------------------------- poses
def test_poses_and_transforms_round_trip_in_float64():
    T = _se3(RNG, 50)
    for k in range(50):
        p = cv.matrix_to_pose(T[k])
        assert p.orientation.w >= 0
        assert np.abs(cv.pose_to_matrix(p) - T[k]).max() < 1e-14
        tf = deserialize_message(serialize_message(cv.matrix_to_transform(T[k][:3])), Transform)
        assert np.abs(cv.transform_to_matrix(tf) - T[k]).max() < 1e-14
        assert np.allclose([p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w],
                           matrix_to_quat(T[k]), atol=0)
    poses = cv.matrices_to_poses(T)
    assert np.array_equal(cv.poses_to_matrices(poses), np.stack([cv.pose_to_matrix(p) for p in poses]))
    assert cv.poses_to_matrices([]).shape == (0, 4, 4)


def test_quaternion_tolerance_and_pose_errors_name_the_field():
    p = Pose()
    p.orientation = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0 + 0.9 * cv.QUAT_NORM_TOL)  # within tolerance
    assert np.array_equal(cv.pose_to_matrix(p), np.eye(4))
    p.orientation.w = 1.0 + 1.5 * cv.QUAT_NORM_TOL
    with pytest.raises(MessageError,
                       match=r"^Pose\.orientation: quaternion norm 1\.0015 is not 1 \(tolerance 0\.001\)"):
        cv.pose_to_matrix(p)
    p.orientation.w, p.position.y = 1.0, math.nan
    with pytest.raises(MessageError, match=r"^cam\.position: non-finite vector"):
        cv.pose_to_matrix(p, name="cam")
    tf = Transform()
    tf.rotation.w = 0.0
    with pytest.raises(MessageError, match=r"^Transform\.rotation: quaternion norm 0 is not 1"):
        cv.transform_to_matrix(tf)
    poses = cv.matrices_to_poses(_se3(RNG, 3))
    poses[2].orientation = Quaternion(x=0.0, y=0.6, z=0.0, w=0.9)  # norm 1.08
    with pytest.raises(MessageError, match=r"^poses\[2\]\.orientation: quaternion norm"):
        cv.poses_to_matrices(poses)
    T = np.eye(4)
    T[0, 1] = 1e-3
    with pytest.raises(MessageError, match=r"^T: rotation not orthonormal"):
        cv.matrix_to_pose(T)
    with pytest.raises(MessageError, match=r"^T: rotation is a reflection"):
        cv.matrix_to_pose(np.diag([1.0, 1.0, -1.0, 1.0]))
    T = np.eye(4)
    T[3, 0] = 0.5
    with pytest.raises(MessageError, match=r"^E\[0\]: last row must be \(0, 0, 0, 1\)"):
        cv.matrices_to_poses(T[None], name="E")
    with pytest.raises(MessageError, match=r"^T: non-finite values"):
        cv.matrix_to_transform(np.full((4, 4), np.nan))


# --------------------------------------------------------------------------- ImageBatch
def test_image_batch_round_trip():
    imgs = [RNG.integers(0, 256, (24, 32, 3), dtype=np.uint8) for _ in range(4)]
    for K, enc in ((K0, "bgr8"), (None, "rgb8")):
        msg = cv.make_image_batch(9, [10, 11, 15, 3], imgs, K, stamp=1_000_000_123, encoding=enc, frame_id="cam")
        msg = deserialize_message(serialize_message(msg), ImageBatch)
        assert msg.batch_id == 9 and msg.header.frame_id == "cam" and cv.stamp_to_ns(msg.header.stamp) == 1_000_000_123
        fid, out, Ks = cv.image_batch_to_arrays(msg)
        assert fid.dtype == np.int64 and fid.tolist() == [10, 11, 15, 3]
        assert all(np.array_equal(a, b) for a, b in zip(out, imgs))
        if K is None:
            assert Ks is None and len(msg.camera_info) == 0
        else:
            assert Ks.shape == (4, 3, 3) and np.array_equal(Ks, np.broadcast_to(K0, (4, 3, 3)))
    ro = project_typestore().deserialize_cdr(serialize_message(msg), "msg_defs/msg/ImageBatch")
    assert all(np.array_equal(a, b) for a, b in zip(cv.image_batch_to_arrays(ro)[1], imgs))


def test_image_batch_validation_names_the_field():
    imgs = [RNG.integers(0, 256, (8, 8, 3), dtype=np.uint8) for _ in range(3)]
    good = cv.make_image_batch(1, [1, 2, 3], imgs, K0)

    def broken(**changes):
        m = deserialize_message(serialize_message(good), ImageBatch)
        for k, v in changes.items():
            setattr(m, k, v)
        return m

    cases = [
        (broken(frame_ids=[1]), r"^ImageBatch\.frame_ids: a batch needs S >= 2 frames, got 1"),
        (broken(frame_ids=[1, 2]), r"^ImageBatch\.images: 3 images for 2 frame_ids"),
        (broken(frame_ids=[4, 7, 4]), r"^ImageBatch\.frame_ids: duplicated frame id 4 at positions \[0, 2\]"),
        (broken(camera_info=list(good.camera_info)[:2]), r"^ImageBatch\.camera_info: length 2, expected 0 or S = 3"),
        (broken(images=[*list(good.images)[:2], cv.array_to_image(np.zeros((8, 9, 3), np.uint8))]),
         r"^ImageBatch\.images\[2\]: image 9x8 does not match images\[0\] 8x8"),
        (broken(images=[*list(good.images)[:2], cv.array_to_image(np.zeros((8, 8), np.float32), "32FC1")]),
         r"^ImageBatch\.images\[2\]\.encoding: '32FC1' is not a colour encoding"),
        (broken(camera_info=[*list(good.camera_info)[:2], cv.K_to_camera_info(K0, 16, 16)]),
         r"^ImageBatch\.camera_info\[2\]: size 16x16 does not match images\[2\] 8x8"),
    ]
    m = broken()
    m.images[1].step = 5
    cases.append((m, r"^ImageBatch\.images\[1\]\.step: 5 is smaller than"))
    for msg, pattern in cases:
        with pytest.raises(MessageError, match=pattern):
            cv.image_batch_to_arrays(msg)
    with pytest.raises(MessageError, match=r"^ImageBatch\.images: 2 images for 3 frame_ids"):
        cv.make_image_batch(1, [1, 2, 3], imgs[:2])
    with pytest.raises(MessageError, match=r"^ImageBatch\.camera_info: K must be"):
        cv.make_image_batch(1, [1, 2, 3], imgs, np.eye(4))


# --------------------------------------------------------------------------- BackboneOutput
def _prediction(S=4, H=12, W=10, L=3, lost=None):
    rng = np.random.default_rng(3)
    E = _se3(rng, S)
    its = np.stack([_se3(rng, S) for _ in range(L - 1)] + [E])
    D = rng.uniform(0.5, 8.0, (S, H, W)).astype(np.float32)
    V = rng.uniform(size=(S, H, W)) > 0.2
    D[~V] = np.where(rng.uniform(size=(~V).sum()) > 0.5, np.nan, 3.0)  # arbitrary where invalid
    C = rng.uniform(0.0, 1.0, (S, H, W)).astype(np.float32)
    K = np.stack([K0 * [[1 + 0.01 * i], [1], [1]] for i in range(S)])
    ir = rng.uniform(size=(S, S))
    ir[0, 1] = np.nan
    return Prediction.from_arrays(E, K, D, confidence=C, valid=V, frame_ids=[5, 9, 2, 40][:S], iterations=its,
                                  lost=lost, backbone="classical-sift", pair_stats={"inlier_ratio": ir})


def test_backbone_output_round_trip_is_exact():
    pred = _prediction(lost=[False, False, True, False])
    header = cv.make_header(1_234_000_000_001, "world")
    msg = cv.prediction_to_backbone_output(pred, 17, header, inference_time=0.25)
    raw = serialize_message(msg)
    for m in (deserialize_message(raw, BackboneOutput),
              project_typestore().deserialize_cdr(raw, "msg_defs/msg/BackboneOutput")):
        back = cv.backbone_output_to_prediction(m)
        assert np.array_equal(back.frame_ids, pred.frame_ids)
        assert np.abs(back.extrinsics - pred.extrinsics).max() < 1e-14
        assert np.abs(back.iterations - pred.iterations).max() < 1e-14 and back.L == 3
        assert np.array_equal(back.intrinsics, pred.intrinsics)
        assert np.array_equal(back.valid, pred.valid)
        assert np.array_equal(back.depth[pred.valid], pred.depth[pred.valid]) and (back.depth[~pred.valid] == 0).all()
        assert np.array_equal(back.confidence, pred.confidence)
        assert back.lost.tolist() == [False, False, True, False]
        ir = pred.pair_stats["inlier_ratio"]
        got = back.pair_stats["inlier_ratio"]
        assert np.array_equal(np.isnan(got), np.isnan(ir))
        assert np.array_equal(got[~np.isnan(ir)], ir[~np.isnan(ir)].astype(np.float32).astype(np.float64))
        assert back.backbone == "classical-sift"
    assert msg.batch_id == 17 and msg.inference_time == 0.25 and msg.header.frame_id == "world"
    assert msg.depth[1].header.stamp == header.stamp and msg.depth[1].encoding == "32FC1"
    ver = cv.prediction_to_backbone_output(pred.replace(pair_stats={}), 1, backbone_version="1.2")
    back = cv.backbone_output_to_prediction(ver)
    assert back.backbone == "classical-sift 1.2" and back.pair_stats == {} and len(ver.inlier_ratio) == 0


def test_backbone_output_frames_are_viewed_in_the_received_bytes():
    """Decoded from received bytes (the nodes' decoder), depth and confidence are read-only views of
    those bytes, adopted by the Prediction without a copy, with the copying path's values and the
    same features bit for bit; frames not equally spaced in the buffer (one image with a longer
    frame id) and a mutable buffer (bytearray) are copied."""
    from geocond_core.learn.features import conditioning_features
    from geocond_ros.typestore import decode_cdr

    pred = _prediction()
    msg = cv.prediction_to_backbone_output(pred, 3)
    raw = bytes(serialize_message(msg))
    view = cv.backbone_output_to_prediction(decode_cdr(raw, "msg_defs/msg/BackboneOutput"))
    copy = cv.backbone_output_to_prediction(deserialize_message(raw, BackboneOutput))
    for field in ("depth", "confidence"):
        a, b = getattr(view, field), getattr(copy, field)
        assert a.base is raw and not a.flags.writeable and not a.flags.c_contiguous  # frames apart in the message
        assert b.flags.owndata and np.array_equal(a, b)
        with pytest.raises(ValueError, match="read-only"):
            a[0, 0, 0] = 1.0
    np.testing.assert_array_equal(conditioning_features(view, stride=2)[1], conditioning_features(copy, stride=2)[1])

    msg.depth[2].header.frame_id = "a-longer-frame-id"  # depth frames no longer equally spaced
    raw2 = bytes(serialize_message(msg))
    p2 = cv.backbone_output_to_prediction(decode_cdr(raw2, "msg_defs/msg/BackboneOutput"))
    assert p2.depth.flags.owndata and p2.confidence.base is raw2
    assert np.array_equal(p2.depth, copy.depth) and np.array_equal(p2.confidence, copy.confidence)
    p3 = cv.backbone_output_to_prediction(decode_cdr(bytearray(raw), "msg_defs/msg/BackboneOutput"))
    assert p3.depth.flags.owndata and p3.confidence.flags.owndata and np.array_equal(p3.depth, copy.depth)


def test_as_transmitted_is_the_message_round_trip_bit_for_bit():
    """``as_transmitted(pred)`` == ``backbone_output_to_prediction(prediction_to_backbone_output(pred))``,
    every array bit for bit (what the assessor relies on to answer as the predictor would)."""
    rng = np.random.default_rng(11)
    pred = _prediction(lost=[False, True, False, False])
    pred = pred.replace(pair_stats={**pred.pair_stats, "other": rng.uniform(size=(4, 4))},
                        tokens=rng.standard_normal((4, 6)).astype(np.float32))
    for version in ("", "2.1"):
        want = cv.backbone_output_to_prediction(cv.prediction_to_backbone_output(pred, 5, backbone_version=version))
        got = cv.as_transmitted(pred, backbone_version=version)
        for f in ("frame_ids", "extrinsics", "iterations", "intrinsics", "depth", "confidence", "valid", "lost"):
            a, b = getattr(got, f), getattr(want, f)
            assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), f
        assert got.backbone == want.backbone and got.tokens is None is want.tokens
        assert set(got.pair_stats) == set(want.pair_stats) == {"inlier_ratio"}
        assert got.pair_stats["inlier_ratio"].tobytes() == want.pair_stats["inlier_ratio"].tobytes()


def test_backbone_output_validation_names_the_field():
    good = cv.prediction_to_backbone_output(_prediction(), 3)

    def broken(fn):
        m = deserialize_message(serialize_message(good), BackboneOutput)
        fn(m)
        return m

    def set_(field, value):
        return lambda m: setattr(m, field, value)

    def depth2(m):
        m.depth[2] = cv.array_to_image(np.ones((10, 12), np.float32), "32FC1")

    def conf1(m):
        m.confidence[1] = cv.array_to_image(np.ones((3, 3), np.float32), "32FC1")

    def enc(m):
        m.depth[0].encoding = "16UC1"

    def neg(m):
        m.depth[3] = cv.array_to_image(-np.ones((12, 10), np.float32), "32FC1")

    def nan(m):
        d = np.ones((12, 10), np.float32)
        d[4, 5] = np.nan
        m.depth[1] = cv.array_to_image(d, "32FC1", allow_nonfinite=True)

    def it_len(m):
        m.iterations[1].cam_from_world = list(m.iterations[1].cam_from_world)[:3]

    def it_pose(m):
        m.iterations[0].cam_from_world[2].orientation = Quaternion(x=0.0, y=0.0, z=0.0, w=1.5)

    def conf_range(m):
        m.confidence[0] = cv.array_to_image(np.full((12, 10), 2.0, np.float32), "32FC1")

    def conf_inf(m):
        c = np.full((12, 10), 0.5, np.float32)
        c[2, 3] = np.inf
        m.confidence[2] = cv.array_to_image(c, "32FC1", allow_nonfinite=True)

    cases = [
        (depth2, r"^BackboneOutput\.depth\[2\]: 32FC1 image 12x10 does not match depth\[0\] 10x12$"),
        (conf1, r"^BackboneOutput\.confidence\[1\]: 32FC1 image 3x3 does not match depth\[0\] 10x12$"),
        (enc, r"^BackboneOutput\.depth\[0\]\.encoding: '16UC1', expected 32FC1"),
        (neg, r"^BackboneOutput\.depth\[3\]: negative depth -1"),
        (nan, r"^BackboneOutput\.depth\[1\]\.data: 1 non-finite 32FC1 values \(first at row 4, col 5\)"),
        (set_("frame_ids", [1]), r"^BackboneOutput\.frame_ids: a batch needs S >= 2 frames, got 1"),
        (set_("frame_ids", [1, 2, 1, 3]), r"^BackboneOutput\.frame_ids: duplicated frame id 1"),
        (set_("intrinsics", [1.0] * 27), r"^BackboneOutput\.intrinsics: length 27, expected 36 \(S = 4\)"),
        (set_("lost", [False] * 3), r"^BackboneOutput\.lost: length 3, expected 4"),
        (set_("cam_from_world", list(good.cam_from_world)[:2]), r"^BackboneOutput\.cam_from_world: length 2"),
        (set_("iterations", []), r"^BackboneOutput\.iterations: empty"),
        (it_len, r"^BackboneOutput\.iterations\[1\]\.cam_from_world: length 3, expected S = 4"),
        (it_pose, r"^BackboneOutput\.iterations\[0\]\.cam_from_world\[2\]\.orientation: quaternion norm"),
        (set_("inlier_ratio", [0.5] * 5), r"^BackboneOutput\.inlier_ratio: length 5, expected 0 or S\*S = 16"),
        (conf_range, r"^BackboneOutput: confidence\[frame 0 \(id 5\)\]: must be normalised to \[0, 1\]"),
        (conf_inf, r"^BackboneOutput: confidence\[frame 2 \(id \d+\)\]: non-finite values"),
    ]
    for fn, pattern in cases:
        with pytest.raises(MessageError, match=pattern):
            cv.backbone_output_to_prediction(broken(fn))
    with pytest.raises(MessageError, match=r"^BackboneOutput\.inference_time: "):
        cv.prediction_to_backbone_output(_prediction(), 3, inference_time=-1.0)


# --------------------------------------------------------------------------- covariance
def test_covariance_from_uncertainty_closed_form():
    u = np.array([0.0, math.log1p(2.0), math.log1p(30.0), 10.0])
    cov = cv.covariance_from_uncertainty(u, translation_norm=2.0)
    assert cov.shape == (4, 36)
    C = cov.reshape(4, 6, 6)
    sig = np.clip(np.expm1(np.minimum(u, math.log1p(180.0))), 0.05, 180.0)  # 0.05 floor, 2, 30, 180 cap
    rad = np.radians(sig)
    for k in range(4):
        assert np.array_equal(C[k], np.diag(np.diag(C[k])))  # diagonal
        assert np.allclose(np.diag(C[k])[3:], rad[k] ** 2, rtol=1e-12)
        chord = max(2 * 2.0 * math.sin(rad[k] / 2), 1e-4)
        assert np.allclose(np.diag(C[k])[:3], chord**2, rtol=1e-12)
        assert np.linalg.eigvalsh(C[k]).min() > 0
    assert np.isclose(C[2, 3, 3], np.radians(30.0) ** 2) and np.isclose(C[3, 0, 0], 16.0)  # 180 deg: chord 2|t|
    # an explicit (e.g. calibrated) angular std replaces expm1(u); zero translation keeps the floor
    C2 = cv.covariance_from_uncertainty(np.zeros(2), [0.0, 1.0], angular_std_deg=[5.0, 5.0]).reshape(2, 6, 6)
    assert np.isclose(C2[0, 4, 4], np.radians(5.0) ** 2) and C2[0, 0, 0] == 1e-8
    assert np.isclose(C2[1, 2, 2], (2 * math.sin(np.radians(5.0) / 2)) ** 2)
    assert cv.covariance_from_uncertainty(0.3).shape == (36,)
    with pytest.raises(MessageError, match=r"^u: non-finite"):
        cv.covariance_from_uncertainty([0.1, np.nan])
    with pytest.raises(MessageError, match=r"^translation_norm: "):
        cv.covariance_from_uncertainty(0.1, -1.0)
    with pytest.raises(MessageError, match=r"^angular_std_deg: "):
        cv.covariance_from_uncertainty(0.1, angular_std_deg=-2.0)


def test_edge_decisions_are_the_message_constants():
    from geocond_core.control import decisions as reliability
    from msg_defs.msg import EdgeReliability

    assert cv.EDGE_DECISIONS == (EdgeReliability.KEEP, EdgeReliability.REFINE, EdgeReliability.PRUNE,
                                 EdgeReliability.REQUEST_VIEWS)
    assert cv.EDGE_DECISIONS == (reliability.KEEP, reliability.REFINE, reliability.PRUNE, reliability.REQUEST_VIEWS)
