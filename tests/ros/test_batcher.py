"""batcher: the node in a subprocess over DDS (its keyframe / window logic: tests/test_keyframes.py,
tests/test_windows.py)."""

from __future__ import annotations


import numpy as np

from node_harness import Probe, start_node, stop

# --------------------------------------------------------------------------- the node over DDS
def _images(n: int, seed: int, H: int = 48, W: int = 64) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(n)]


def _wait_matched(probe: Probe, pubs, subs, proc, timeout: float = 20.0) -> None:
    ok = probe.spin_until(lambda: all(p.get_subscription_count() > 0 for p in pubs)
                          and all(s.get_publisher_count() > 0 for s in subs), timeout, proc)
    assert ok, stop(proc)[1]


def test_batches_of_S_with_stride_and_bad_images_counted(rclpy_context):
    from sensor_msgs.msg import CameraInfo, Image

    from geocond_ros.conversions import K_to_camera_info, array_to_image, image_to_array, make_header
    from geocond_ros.qos import batch_qos, reliable_qos
    from msg_defs.msg import ImageBatch

    proc = start_node("batcher", "--batch-size", "3", "--stride", "2", "--first-frame-id", "100",
                      ros_args=("-p", "input_reliable:=true", "-p", "input_depth:=50", "-p", "camera_info_match:=stamp",
                                "-p", "diagnostics_period:=0.2", "-p", "frame_id:=cam"))
    probe = Probe(rclpy_context)
    try:
        pub_img = probe.node.create_publisher(Image, "/camera/image_raw", reliable_qos(50))
        pub_info = probe.node.create_publisher(CameraInfo, "/camera/camera_info", reliable_qos(50))
        sub = probe.collect("/geocond/image_batch", ImageBatch, batch_qos(10))
        _wait_matched(probe, [pub_img, pub_info], [sub], proc)
        probe.spin_for(0.3)

        imgs = _images(7, seed=1)
        encodings = ["rgb8", "bgr8", "rgb8", "mono8", "rgb8", "rgb8", "rgb8"]
        imgs[3] = np.repeat(imgs[3][:, :, :1], 3, axis=2)  # mono8 needs equal channels
        base_ns = 1_700_000_000_000_000_000
        sent = []

        def publish_valid(k: int) -> None:
            hdr = make_header(base_ns + k * 100_000_000, "cam_optical")
            K = np.array([[100.0 + k, 0, 32], [0, 100.0 + k, 24], [0, 0, 1]])
            pub_info.publish(K_to_camera_info(K, 64, 48, hdr))
            a = imgs[k] if encodings[k] != "mono8" else imgs[k][:, :, 0]
            msg = array_to_image(a, encodings[k], hdr)
            pub_img.publish(msg)
            sent.append((msg, K))

        def bad(kind: str) -> Image:
            hdr = make_header(base_ns + 999, "cam_optical")
            if kind == "encoding":
                m = array_to_image(imgs[0], "rgb8", hdr)
                m.encoding = "yuv422_weird"
            elif kind == "size":
                m = array_to_image(_images(1, 9, H=24, W=32)[0], "rgb8", hdr)
            elif kind == "huge":
                m = Image(header=hdr, height=10, width=10_000, encoding="rgb8", step=30_000)
            else:  # data length inconsistent with height * step
                m = array_to_image(imgs[0], "rgb8", hdr)
                m.data = m.data[:-7]
            return m

        rejections = []

        def publish_bad(kind: str) -> None:
            n = len(rejections) + 1
            pub_img.publish(bad(kind))
            ok = probe.spin_until(lambda: int(probe.last_diag("/batcher").get("rejected", 0)) >= n, 10.0, proc)
            assert ok, (kind, probe.last_diag("/batcher"))
            rejections.append(probe.last_diag("/batcher")["last_rejection"])

        publish_valid(0)
        publish_bad("encoding")
        publish_valid(1)
        publish_bad("size")
        publish_valid(2)
        publish_bad("huge")
        publish_valid(3)
        publish_bad("data")
        for k in range(4, 7):
            publish_valid(k)
        assert probe.spin_until(lambda: len(probe.got["/geocond/image_batch"]) >= 3, 20.0, proc)
        probe.spin_until(lambda: int(probe.last_diag("/batcher").get("published", 0)) >= 3, 5.0, proc)
        diag = probe.last_diag("/batcher")
    finally:
        probe.close()
        rc, out = stop(proc)
    assert rc == 0, out

    assert rejections[0].startswith("Image.encoding") and "yuv422_weird" in rejections[0]
    assert rejections[1].startswith("Image.width") and "64x48" in rejections[1]
    assert rejections[2].startswith("Image.width") and "8192" in rejections[2]
    assert rejections[3].startswith("Image.data")
    assert diag["rejected"] == "4" and diag["published"] == "3" and diag["keyframes"] == "7"

    batches = probe.got["/geocond/image_batch"]
    assert len(batches) == 3
    assert [b.batch_id for b in batches] == [0, 1, 2]
    assert [list(b.frame_ids) for b in batches] == [[100, 101, 102], [102, 103, 104], [104, 105, 106]]
    for b, start in zip(batches, (0, 2, 4)):
        assert b.header.frame_id == "cam"
        newest = sent[start + 2][0].header.stamp
        assert (b.header.stamp.sec, b.header.stamp.nanosec) == (newest.sec, newest.nanosec)
        assert len(b.images) == len(b.camera_info) == 3
        for k in range(3):
            msg, K = sent[start + k]
            im = b.images[k]
            assert im.encoding == msg.encoding and bytes(im.data) == bytes(msg.data)
            assert (im.header.stamp.sec, im.header.stamp.nanosec) == (msg.header.stamp.sec, msg.header.stamp.nanosec)
            np.testing.assert_array_equal(image_to_array(im), image_to_array(msg))
            # matched by stamp: each frame carries its own K
            np.testing.assert_array_equal(np.asarray(b.camera_info[k].k).reshape(3, 3), K)


def test_motion_keyframes_without_camera_info_best_effort_input(rclpy_context):
    from sensor_msgs.msg import Image

    from geocond_ros.conversions import array_to_image, image_batch_to_arrays, make_header
    from geocond_ros.qos import batch_qos, reliable_qos
    from msg_defs.msg import ImageBatch

    # default input QoS (best effort) must match a reliable publisher such as the bag player
    proc = start_node("batcher", "--batch-size", "2", "--stride", "1", "--keyframe-policy", "motion",
                      "--min-motion", "10", "--camera-info-topic", "", "--image-topic", "/cam2/image",
                      ros_args=("-p", "first_batch_id:=7", "-p", "size_reset_count:=2",
                                "-p", "diagnostics_period:=0.2"))
    probe = Probe(rclpy_context)
    try:
        pub = probe.node.create_publisher(Image, "/cam2/image", reliable_qos(20))
        sub = probe.collect("/geocond/image_batch", ImageBatch, batch_qos(10))
        _wait_matched(probe, [pub], [sub], proc)
        probe.spin_for(0.3)
        a, b, c = _images(3, seed=5)
        stream = [a, a, a, b, b, c]  # keyframes: a, b, c
        for k, im in enumerate(stream):
            pub.publish(array_to_image(im, "rgb8", make_header(1_000 + k, "cam2")))
            probe.spin_for(0.03)
        assert probe.spin_until(lambda: len(probe.got["/geocond/image_batch"]) >= 2, 15.0, proc)
        # the camera switches to 32x24: the first such image is rejected, the second restarts the stream
        small = _images(3, seed=6, H=24, W=32)
        for k, im in enumerate(small):
            pub.publish(array_to_image(im, "rgb8", make_header(2_000 + k, "cam2")))
            probe.spin_for(0.03)
        assert probe.spin_until(lambda: len(probe.got["/geocond/image_batch"]) >= 3, 15.0, proc)
        probe.spin_until(lambda: probe.last_diag("/batcher").get("published") == "3", 5.0, proc)
        diag = probe.last_diag("/batcher")
    finally:
        probe.close()
        rc, out = stop(proc)
    assert rc == 0, out
    assert "image size changed from 64x48 to 32x24" in out
    assert diag["rejected"] == "1" and diag["size_changes"] == "1" and diag["image_size"] == "32x24"
    assert diag["last_rejection"].startswith("Image.width: image 32x24 does not match the stream's 64x48")
    batches = probe.got["/geocond/image_batch"]
    assert [m.batch_id for m in batches] == [7, 8, 9]
    assert [list(m.frame_ids) for m in batches] == [[0, 1], [1, 2], [3, 4]]
    np.testing.assert_array_equal(image_batch_to_arrays(batches[2])[1][1], small[2])
    decoded = [image_batch_to_arrays(m) for m in batches]
    assert all(K is None for _, _, K in decoded)
    np.testing.assert_array_equal(decoded[0][1][0], a)
    np.testing.assert_array_equal(decoded[0][1][1], b)
    np.testing.assert_array_equal(decoded[1][1][1], c)


def test_eviction_policy_uses_the_predictor_edge_scores(rclpy_context):
    from sensor_msgs.msg import Image

    from geocond_ros.conversions import array_to_image, make_header
    from geocond_ros.qos import batch_qos, output_qos, reliable_qos
    from msg_defs.msg import EdgeReliability, EdgeReliabilityArray, ImageBatch

    proc = start_node("batcher", "--batch-size", "3", "--stride", "1", "--eviction-policy", "uncertainty",
                      "--camera-info-topic", "",
                      ros_args=("-p", "input_reliable:=true", "-p", "diagnostics_period:=0.2"))
    probe = Probe(rclpy_context)
    try:
        pub = probe.node.create_publisher(Image, "/camera/image_raw", reliable_qos(20))
        pub_edges = probe.node.create_publisher(EdgeReliabilityArray, "/geocond/edges", output_qos(10))
        sub = probe.collect("/geocond/image_batch", ImageBatch, batch_qos(10))
        _wait_matched(probe, [pub, pub_edges], [sub], proc)
        probe.spin_for(0.3)
        imgs = _images(4, seed=2)
        for k in range(3):
            pub.publish(array_to_image(imgs[k], "rgb8", make_header(10 + k, "cam")))
        assert probe.spin_until(lambda: len(probe.got["/geocond/image_batch"]) >= 1, 15.0, proc)
        msg = EdgeReliabilityArray(batch_id=0, feature_names=["parallax"])
        for i, j, u in ((0, 1, 5.0), (1, 2, 5.0), (0, 2, 0.1)):
            msg.edges.append(EdgeReliability(frame_i=i, frame_j=j, uncertainty=u, features=[1.0]))
        pub_edges.publish(msg)
        assert probe.spin_until(lambda: probe.last_diag("/batcher").get("edges_observed") == "3", 10.0, proc)
        pub.publish(array_to_image(imgs[3], "rgb8", make_header(13, "cam")))
        assert probe.spin_until(lambda: len(probe.got["/geocond/image_batch"]) >= 2, 15.0, proc)
        probe.spin_until(lambda: probe.last_diag("/batcher").get("evicted") == "1", 5.0, proc)
        diag = probe.last_diag("/batcher")
    finally:
        probe.close()
        rc, out = stop(proc)
    assert rc == 0, out
    assert [list(m.frame_ids) for m in probe.got["/geocond/image_batch"]] == [[0, 1, 2], [0, 2, 3]]
    assert diag["evicted"] == "1"


def test_bad_parameters_exit_2():
    proc = start_node("batcher", "--batch-size", "1")
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 2 and "batch_size" in out
