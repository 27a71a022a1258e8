"""End to end through the CLI: render -> dataset build -> train -> eval (table and scene folder)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from geocond_core.cli import main
from geocond_core.learn.head import load_checkpoint
from geocond_core.metrics import ause
from geocond_core.pairtable import load_table


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("cli")
    assert main(["dataset", "build", "--family", "indoor", "--scenes", "8", "--frames", "8", "--tuple-size", "4",
                 "--tuples-per-scene", "2", "--permutations", "3", "--width", "240", "--height", "180",
                 "--workers", "2", "--quiet", "--seed", "1", "--out", str(d / "table")]) == 0
    assert main(["train", str(d / "table"), "--teacher", "gt", "--seed", "0", "--max-epochs", "80", "--quiet",
                 "--out", str(d / "head.pt")]) == 0
    return d


def test_trained_head_beats_native_confidence_on_validation(workdir: Path):
    model = load_checkpoint(workdir / "head.pt")
    val = load_table(workdir / "table").split("val")
    u = model.predict(val["phi"], val["psi"]).uncertainty
    assert ause(val["err_ff"], u) < ause(val["err_ff"], val["native"])
    assert model.metrics["best_val_loss"] < model.metrics["first_val_loss"]
    assert model.data["n_train_scenes"] >= 1 and model.teacher == "gt"


def test_train_auto_selects_a_teacher_on_validation(workdir: Path, capsys):
    out = workdir / "auto.pt"
    assert main(["train", str(workdir / "table"), "--teacher", "auto", "--max-epochs", "30", "--quiet",
                 "--out", str(out)]) == 0
    model = load_checkpoint(out)
    sel = model.metrics["teacher_selection"]
    assert {"orbit", "gt", "gt-fail"} <= set(sel) and model.teacher == min(sel, key=sel.get)
    assert model.metrics["val_ause"] == pytest.approx(sel[model.teacher])
    assert f"-> {model.teacher}" in capsys.readouterr().out
    from geocond_core.evaluation.evaluate import best_gate_threshold

    val = load_table(workdir / "table").split("val")
    assert model.gate_threshold == best_gate_threshold(val["err_ff"], val["err_ba"],
                                                       model.predict(val["phi"], val["psi"]).gate)


def test_eval_on_a_table_writes_the_report(workdir: Path):
    rep = workdir / "rep"
    assert main(["eval", str(workdir / "table"), "--model", str(workdir / "head.pt"), "--split", "all",
                 "--report", str(rep)]) == 0
    metrics = json.loads((rep / "metrics.json").read_text())
    assert metrics["n_pairs"] == len(load_table(workdir / "table"))
    assert {"geocond", "native", "parallax", "inlier", "orbit"} <= set(metrics["ause"])
    assert set(metrics["auc"]) == {"ff", "ba", "gate", "oracle"}
    assert (rep / "sparsification.png").is_file() and "| geocond |" in (rep / "report.md").read_text()
    iv = metrics["intervals"]
    assert iv["n_scenes"] == 8 and set(iv["comparisons"]) == {"ause_geocond_minus_orbit", "ause_geocond_over_native",
                                                             "auc30_gate_minus_best"}
    assert [r["threshold"] for r in metrics["gate_sweep"]][:2] == [0.0, 0.1]


def test_eval_learning_curve_and_no_intervals(workdir: Path):
    rep = workdir / "rep_curve"
    table = str(workdir / "table")
    assert main(["eval", table, "--model", str(workdir / "head.pt"), "--split", "test", "--train-table", table,
                 "--learning-curve", "1,2", "--seeds", "2", "--max-epochs", "20", "--boot", "0",
                 "--report", str(rep)]) == 0
    metrics = json.loads((rep / "metrics.json").read_text())
    assert "intervals" not in metrics
    assert [(r["n_train_scenes"], len(r["values"])) for r in metrics["learning_curve"]] == [(1, 2), (2, 2)]
    for bad in ("0", "2,x"):
        with pytest.raises(SystemExit):
            main(["eval", table, "--learning-curve", bad, "--report", str(rep)])


def test_eval_on_a_rendered_scene_folder(workdir: Path):
    scene = workdir / "scene"
    assert main(["render", str(scene), "--family", "object", "--frames", "5", "--trajectory", "orbit",
                 "--seed", "3", "--width", "240", "--height", "180"]) == 0
    rep = workdir / "rep_scene"
    assert main(["eval", str(scene), "--model", str(workdir / "head.pt"), "--tuple-size", "4",
                 "--report", str(rep)]) == 0
    metrics = json.loads((rep / "metrics.json").read_text())
    assert metrics["n_pairs"] == 2 * 6  # two sliding windows of 4 frames
    assert metrics["families"] == ["object"]
    # one scene: no between-scene variation to resample, so no interval
    assert metrics["intervals"]["n_scenes"] == 1 and metrics["intervals"]["ause"]["geocond"] == [None, None]


def test_eval_refuses_unknown_data(tmp_path: Path, workdir: Path, capsys):
    assert main(["eval", str(tmp_path), "--model", str(workdir / "head.pt"), "--report", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("geocond eval: error: ") and "neither a pair table" in err and err.count("\n") == 1


def test_eval_with_the_posegraph_experiment(workdir: Path):
    rep = workdir / "rep_pg"
    val_err = np.sort(load_table(workdir / "table").split("val")["err_ff"])
    tau = 0.5 * (val_err[len(val_err) // 2 - 1] + val_err[len(val_err) // 2])  # failures and successes in val
    assert main(["eval", str(workdir / "table"), "--model", str(workdir / "head.pt"), "--split", "test",
                 "--posegraph", "--posegraph-family", "indoor", "--posegraph-sets", "2", "--posegraph-tau", f"{tau:.6f}",
                 "--report", str(rep)]) == 0
    metrics = json.loads((rep / "metrics.json").read_text())
    assert {"uniform", "geocond", "oracle", "gnc", "gnc_geocond"} <= set(metrics["posegraph"])
    assert (rep / "posegraph" / "report.md").is_file() and "## Pose-graph fusion" in (rep / "report.md").read_text()


def test_eval_on_a_scene_folder_without_depth(tmp_path: Path):
    """Depth-less folders (imported photos) evaluate end to end: gt_* NaN, no parallax plot, the
    single-pass baselines by default (no orbit column)."""
    from geocond_core.data.scene_folder import write_scene_folder
    from geocond_core.data.synth import render_scene

    seq = render_scene("object", 5, "orbit", 3, 160, 120)
    folder = tmp_path / "nodepth"
    write_scene_folder(folder, seq.images, seq.K, seq.cam_from_world)
    assert main(["eval", str(folder), "--report", str(tmp_path / "rep"), "--boot", "0", "--tuple-size", "3"]) == 0
    m = json.loads((tmp_path / "rep" / "metrics.json").read_text())
    assert {"geocond", "native", "parallax", "inlier", "cycle"} <= set(m["ause"]) and "orbit" not in m["ause"]
    assert not (tmp_path / "rep" / "error_vs_parallax.png").exists()
    assert main(["eval", str(folder), "--report", str(tmp_path / "rep2"), "--boot", "0", "--tuple-size", "3",
                 "--baselines", "native,orbit", "--permutations", "3", "--backbone", "classical"]) == 0
    m = json.loads((tmp_path / "rep2" / "metrics.json").read_text())
    assert {"geocond", "native", "orbit"} <= set(m["ause"]) and not {"parallax", "inlier", "cycle"} & set(m["ause"])
