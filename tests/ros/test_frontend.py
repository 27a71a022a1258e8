"""frontend: the node in a subprocess over DDS against the ClassicalBackbone run in-process."""

from __future__ import annotations


import numpy as np
import pytest

from node_harness import Probe, start_node, stop

from geocond_ros.nodes.frontend import parse_options, validated_weights_path


@pytest.fixture(scope="module")
def scene():
    from geocond_core.data.synth import render_scene

    return render_scene("indoor", 5, "forward", seed=3)


def test_weights_and_options_validation(tmp_path):
    assert validated_weights_path("", "classical") is None
    with pytest.raises(ValueError, match="weights: backbone 'vggt' needs"):
        validated_weights_path("", "vggt")
    with pytest.raises(ValueError, match="URL"):
        validated_weights_path("https://example.org/model.pt", "vggt")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        validated_weights_path(str(tmp_path / "missing.pt"), "vggt")
    (tmp_path / "w.pt").write_bytes(b"x")
    assert validated_weights_path(str(tmp_path / "w.pt"), "vggt") == tmp_path / "w.pt"
    assert parse_options('{"max_keypoints": 512}') == {"max_keypoints": 512}
    with pytest.raises(ValueError, match="backbone_options"):
        parse_options("[1, 2]")


def test_output_matches_classical_backbone_and_bad_batches_counted(rclpy_context, scene):
    from geocond_core.backbones.classical import ClassicalBackbone
    from geocond_ros.conversions import backbone_output_to_prediction, make_image_batch
    from geocond_ros.qos import batch_qos, output_qos
    from msg_defs.msg import BackboneOutput, ImageBatch

    proc = start_node("frontend", ros_args=("-p", "diagnostics_period:=0.2"))
    probe = Probe(rclpy_context)
    try:
        pub = probe.node.create_publisher(ImageBatch, "/geocond/image_batch", batch_qos(10))
        sub = probe.collect("/geocond/backbone_output", BackboneOutput, output_qos(10))
        ok = probe.spin_until(lambda: pub.get_subscription_count() > 0 and sub.get_publisher_count() > 0, 30.0, proc)
        assert ok, stop(proc)[1]
        probe.spin_for(0.3)
        ims, K = scene.images, scene.K
        orders = {0: [0, 1, 2, 3], 3: [4, 3, 2, 1]}
        stamp = 1_700_000_000_123_456_789
        good0 = make_image_batch(0, [10 + i for i in orders[0]], list(ims[orders[0]]), K[orders[0]], stamp,
                                 frame_id="cam")
        bad1 = make_image_batch(1, [0, 1, 2], list(ims[:3]), K[:3], stamp)
        bad1.images = bad1.images[:2]  # 2 images for 3 frame ids
        bad2 = make_image_batch(2, [0, 1, 2], list(ims[:3]), None, stamp)  # classical needs K
        good3 = make_image_batch(3, [10 + i for i in orders[3]], list(ims[orders[3]]), K[orders[3]], stamp + 1,
                                 frame_id="cam")
        for m in (good0, bad1, bad2, good3):
            pub.publish(m)
        assert probe.spin_until(lambda: len(probe.got["/geocond/backbone_output"]) >= 2, 60.0, proc)
        probe.spin_until(lambda: int(probe.last_diag("/frontend").get("published", 0)) >= 2, 5.0, proc)
        diag = probe.last_diag("/frontend")
        rejections = {d.get("last_rejection", "") for d in probe.diagnostics["/frontend"]}
    finally:
        probe.close()
        rc, out = stop(proc)
    assert rc == 0, out

    outs = probe.got["/geocond/backbone_output"]
    assert [o.batch_id for o in outs] == [0, 3]
    assert diag["received"] == "4" and diag["rejected"] == "2" and diag["dropped"] == "0"
    assert diag["published"] == "2" and diag["backbone"] == "classical"
    assert any(r.startswith("ImageBatch.camera_info") for r in rejections)
    backbone = ClassicalBackbone()
    for o, bid in zip(outs, (0, 3)):
        idx = orders[bid]
        ref = backbone(list(ims[idx]), K[idx], [10 + i for i in idx])
        got = backbone_output_to_prediction(o)
        assert o.backbone_name == ref.backbone and o.inference_time > 0
        assert o.header.frame_id == "cam_world"
        assert o.header.stamp.nanosec == (stamp + (bid == 3)) % 10**9
        np.testing.assert_array_equal(got.frame_ids, ref.frame_ids)
        np.testing.assert_array_equal(got.lost, ref.lost)
        np.testing.assert_allclose(got.extrinsics, ref.extrinsics, atol=1e-9)
        np.testing.assert_allclose(got.iterations, ref.iterations, atol=1e-9)
        np.testing.assert_allclose(got.intrinsics, ref.intrinsics, atol=0)
        np.testing.assert_array_equal(got.valid, ref.valid & (ref.depth > 0))
        np.testing.assert_array_equal(got.depth[got.valid], ref.depth[got.valid])
        np.testing.assert_array_equal(got.confidence, ref.confidence)
        np.testing.assert_allclose(got.pair_stats["inlier_ratio"], ref.pair_stats["inlier_ratio"], rtol=1e-6)


@pytest.mark.parametrize("args,needle", [
    (("--backbone", "vggt"), "weights: backbone 'vggt' needs"),
    (("--weights", "/nonexistent/model.pt"), "does not exist"),
    (("--weights", "https://example.org/vggt.pt", "--backbone", "vggt"), "URL"),
    (("--backbone-options", '{"max_keypoints": 2}'), "max_keypoints"),
    (("--backbone", "nope"), "backbone: unknown 'nope'"),
    (("--backbone", "dust3r", "--weights", __file__), "adapter-only"),
])
def test_bad_parameters_exit_2(args, needle):
    proc = start_node("frontend", *args)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 2, out
    assert needle in out
