"""The bundled bag is what its committed generator makes, and stays small.

Rendered images, camera info and ground truth are numpy arithmetic and regenerate bit for bit on
any x86-64 machine. The classical backbone's outputs go through pycolmap RANSAC and Ceres, whose
vectorised floating point differs across CPUs (AVX2 vs AVX-512) in the last bits; measured
between two machines: poses up to 5e-5, depths up to 6e-4 (relative 1e-4), the [0, 1] confidence
up to 1.7e-3 (it is a function of reprojection residuals). So backbone outputs
are compared field by field with those tolerances (x20), everything else byte for byte, and a
second run on the same machine must be byte-identical to the first.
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
    for a, b in zip(new, old):
        if a.topic != "/geocond/backbone_output":
            assert bytes(a.data) == bytes(b.data), a.topic
            continue
        (ea, fa), (eb, fb) = _backbone_fields(bytes(a.data)), _backbone_fields(bytes(b.data))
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
