"""The bundled bag is what its committed generator makes, and stays small.

Camera info and ground truth regenerate bit for bit on any x86-64 machine. Rendered images are
numpy arithmetic whose vectorised transcendental functions differ across CPUs in the last bit,
which moves a pixel by one grey level where a value lies next to a rounding boundary (seen: 1-2
of 230,400 values per 320 x 240 image, AMD EPYC against the machine that made the bag), so pixels
are compared to within one level on at most 1e-4 of them. On such images the classical backbone
may settle on another RANSAC hypothesis (seen: 2 of 18 batches with other poses and depth), so a
batch's backbone output is compared only where its images are byte-identical to the bundled ones
(8 of 18 on that host; otherwise its structure: ids, frames, backbone, sizes, stamp). Even on
identical images the backbone's pycolmap RANSAC and Ceres differ across CPUs (AVX2 vs AVX-512)
in the last bits; measured between two machines: poses up to 5e-5, depths up to 6e-4 (relative
1e-4), the [0, 1] confidence up to 1.7e-3 (a function of reprojection residuals). So backbone
outputs are compared field by field with those tolerances (x20), everything else byte for byte,
and a second run on the same machine must be byte-identical to the first.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from geocond_ros.bag import BagReader

ROOT = Path(__file__).resolve().parents[2]
BAG = ROOT / "bags" / "demo"


def test_bundled_bag_content_and_size():
    reader = BagReader(BAG)
    assert reader.issues == []
    counts = {t: 0 for t in ("/geocond/image_batch", "/geocond/backbone_output", "/geocond/ground_truth")}
    for m in reader.messages():
        counts[m.topic] += 1
    assert counts == {t: 18 for t in counts}  # 3 streams x 6 tuples
    assert sum(p.stat().st_size for p in BAG.iterdir()) <= 20 * 2**20


def _generate(*outs: Path) -> None:
    """Run the generator once per folder, all at once (it is single-threaded)."""
    procs = [subprocess.Popen([sys.executable, str(ROOT / "bags" / "generate.py"), "--out", str(o)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for o in outs]
    for proc in procs:
        _, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, err


def _backbone_fields(data: bytes) -> tuple[dict, dict]:
    """(exact fields, float arrays) of a raw BackboneOutput."""
    from rclpy.serialization import deserialize_message

    from geocond_ros.conversions import backbone_output_to_prediction
    from msg_defs.msg import BackboneOutput

    msg = deserialize_message(data, BackboneOutput)
    pred = backbone_output_to_prediction(msg)
    exact = {"batch_id": msg.batch_id, "backbone": (msg.backbone_name, msg.backbone_version),
             "frame_ids": list(msg.frame_ids), "lost": pred.lost.tolist(), "valid": pred.valid.tolist(),
             "shape": pred.depth.shape, "stamp": (msg.header.stamp.sec, msg.header.stamp.nanosec)}
    floats = {"extrinsics": pred.extrinsics, "iterations": pred.iterations, "intrinsics": pred.intrinsics,
              "depth": pred.depth, "confidence": pred.confidence}
    return exact, floats


def _assert_same_image_batch(new: bytes, old: bytes) -> int:
    """Every field equal, pixels to within one grey level on at most 1e-4 of the values; returns the batch id."""
    from rclpy.serialization import deserialize_message

    from msg_defs.msg import ImageBatch

    a, b = deserialize_message(new, ImageBatch), deserialize_message(old, ImageBatch)
    assert (a.header, a.batch_id, list(a.frame_ids), a.camera_info) == (b.header, b.batch_id, list(b.frame_ids),
                                                                          b.camera_info)
    assert len(a.images) == len(b.images)
    for k, (ia, ib) in enumerate(zip(a.images, b.images)):
        assert (ia.header, ia.height, ia.width, ia.encoding, ia.is_bigendian, ia.step) == \
            (ib.header, ib.height, ib.width, ib.encoding, ib.is_bigendian, ib.step), f"images[{k}]"
        d = np.abs(np.frombuffer(bytes(ia.data), np.uint8).astype(np.int16)
                   - np.frombuffer(bytes(ib.data), np.uint8).astype(np.int16))
        assert d.size == len(ib.data) and d.max(initial=0) <= 1 and np.count_nonzero(d) <= 1e-4 * d.size, \
            f"batch {a.batch_id} images[{k}]: {np.count_nonzero(d)} values differ, by up to {d.max(initial=0)}"
    return int(a.batch_id)


@pytest.fixture(scope="module")
def regenerations(tmp_path_factory) -> tuple[Path, Path]:
    """Two independent runs of the generator (same folder name: the MCAP file is named after it)."""
    outs = (tmp_path_factory.mktemp("regen") / "demo", tmp_path_factory.mktemp("regen2") / "demo")
    _generate(*outs)
    return outs


@pytest.fixture(scope="module")
def regenerated(regenerations: tuple[Path, Path]) -> Path:
    return regenerations[0]


def test_regeneration_matches_the_bundled_bag(regenerated: Path):
    out = regenerated
    assert (out / "metadata.yaml").read_bytes() == (BAG / "metadata.yaml").read_bytes()
    new, old = list(BagReader(out).messages()), list(BagReader(BAG).messages())
    assert [(m.topic, m.log_time_ns) for m in new] == [(m.topic, m.log_time_ns) for m in old]
    same_images: dict[int, bool] = {}
    for a, b in zip(new, old):
        if a.topic == "/geocond/image_batch":
            same_images[_assert_same_image_batch(bytes(a.data), bytes(b.data))] = bytes(a.data) == bytes(b.data)
            continue
        if a.topic != "/geocond/backbone_output":
            assert bytes(a.data) == bytes(b.data), a.topic
            continue
        (ea, fa), (eb, fb) = _backbone_fields(bytes(a.data)), _backbone_fields(bytes(b.data))
        structure = ("batch_id", "backbone", "frame_ids", "shape", "stamp")
        assert {k: ea[k] for k in structure} == {k: eb[k] for k in structure}
        if not same_images[ea["batch_id"]]:  # images one grey level apart somewhere (another CPU)
            continue
        assert ea == eb
        np.testing.assert_allclose(fa["extrinsics"], fb["extrinsics"], rtol=0, atol=1e-3)
        np.testing.assert_allclose(fa["iterations"], fb["iterations"], rtol=0, atol=1e-3)
        np.testing.assert_allclose(fa["intrinsics"], fb["intrinsics"], rtol=1e-6, atol=0)
        np.testing.assert_allclose(fa["depth"], fb["depth"], rtol=2e-3, atol=1e-6)
        np.testing.assert_allclose(fa["confidence"], fb["confidence"], rtol=0, atol=0.02)  # [0, 1]; 1.7e-3 seen


def test_regeneration_is_bit_for_bit_on_one_machine(regenerations: tuple[Path, Path]):
    first, second = regenerations
    for name in ("demo.mcap", "metadata.yaml"):
        assert (second / name).read_bytes() == (first / name).read_bytes(), name
