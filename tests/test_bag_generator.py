"""The bundled bag is what its committed generator makes, bit for bit, and stays small."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from geocond_ros.bag import BagReader

ROOT = Path(__file__).resolve().parent.parent
BAG = ROOT / "bags" / "demo"


def test_bundled_bag_content_and_size():
    reader = BagReader(BAG)
    assert reader.issues == []
    counts = {t: 0 for t in ("/geocond/image_batch", "/geocond/backbone_output", "/geocond/ground_truth")}
    for m in reader.messages():
        counts[m.topic] += 1
    assert counts == {t: 12 for t in counts}
    assert sum(p.stat().st_size for p in BAG.iterdir()) <= 20 * 2**20


def test_regeneration_is_bit_for_bit(tmp_path: Path):
    out = tmp_path / "demo"  # same folder name: the MCAP file is named after it
    proc = subprocess.run([sys.executable, str(ROOT / "bags" / "generate.py"), "--out", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    for name in ("demo.mcap", "metadata.yaml"):
        assert (out / name).read_bytes() == (BAG / name).read_bytes(), name
