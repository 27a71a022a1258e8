"""The README's first command: `geocond demo` on the bundled bag, end to end (real graph over DDS)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_demo_prints_the_reliability_table_and_writes_the_report(tmp_path: Path, ros_domain: int):
    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "-m", "geocond_core.cli", "demo", "--out", str(out)], cwd=ROOT,
                          capture_output=True, text=True, timeout=400, env=dict(os.environ))
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "AUSE (lower is better): GeoCond" in proc.stdout
    assert "rotation averaging, median global error over the same 45 frames" in proc.stdout
    assert "backbone flag" in proc.stdout and "uniform without flagged edges" in proc.stdout
    summary = json.loads((out / "report" / "metrics.json").read_text())
    assert summary["n_batches"] == 18 and summary["n_edges"] == 180  # 3 streams x 6 tuples x 10 pairs
    assert set(summary["auc30"]) == {"ff", "ba", "gate"}
    assert summary["ause"]["geocond"] < summary["ause"]["native"]
    assert "backbone_flag" in summary["ause"] and summary["n_flagged_edges"] > 0
    # fair accounting: every method scored on the same 45 frames (3 streams of 15)
    assert summary["n_frames"] == 45
    assert {r["n"] for r in summary["rotation_averaging"].values()} == {45}
    assert {"uniform", "uniform_unflagged", "native", "gnc", "geocond", "geocond_gnc", "oracle"} <= \
        set(summary["rotation_averaging"])
    ra = summary["rotation_averaging_median_deg"]
    assert ra["geocond"] < ra["uniform"]
    assert (out / "report" / "edges.csv").read_text().count("\n") == 181
