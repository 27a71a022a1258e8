"""The offline evaluator on a synthetic table with a known error model."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from geocond_core.evaluation.evaluate import STRATA, auc_policies, evaluate, ranking_metrics, scene_intervals, stratified_metrics
from geocond_core.reports.evaluation import write_report
from geocond_core.metrics import auc
from geocond_core.pairtable import PairTable
from geocond_core.learn.train import TrainConfig, train_head

from synthetic_table import synthetic_table


@pytest.fixture(scope="module")
def table():
    return synthetic_table()


@pytest.fixture(scope="module")
def model(table):
    return train_head(table, TrainConfig(teacher="gt", max_epochs=40, patience=10)).model


def test_score_equal_to_true_error_has_zero_ause(table):
    e = table["err_ff"]
    r = ranking_metrics(e, {"oracle": e, "anti": -e})
    assert r["oracle"]["ause"] == pytest.approx(0.0, abs=1e-12)
    assert r["oracle"]["spearman"] == pytest.approx(1.0)
    assert r["anti"]["ause"] > 0.3


def test_scores_with_nan_use_their_finite_pairs(table):
    e = table["err_ff"]
    s = e.copy()
    s[:10] = np.nan
    assert ranking_metrics(e, {"partial": s})["partial"]["n"] == len(e) - 10


def test_auc_policies():
    ff = np.array([1.0, 40.0, 3.0, 50.0])
    ba = np.array([2.0, 5.0, 30.0, 60.0])
    gate = np.array([0.1, 0.9, 0.2, 0.6])
    out = auc_policies(ff, ba, gate)
    assert out["gate"]["30"] == pytest.approx(auc(np.array([1.0, 5.0, 3.0, 60.0]), 30))
    assert out["oracle"]["30"] == pytest.approx(auc(np.minimum(ff, ba), 30))
    assert out["oracle"]["10"] >= max(out["ff"]["10"], out["ba"]["10"])
    assert set(out["ff"]) == {"5", "10", "20", "30"}


def test_gate_operating_points():
    from geocond_core.evaluation.evaluate import gate_operating_points

    ff = np.array([1.0, 40.0, 3.0, 50.0])
    ba = np.array([2.0, 5.0, 30.0, 60.0])
    gate = np.array([0.1, 0.9, 0.2, 0.6])
    rows = gate_operating_points(ff, ba, gate, thresholds=(0.0, 0.5, 0.95))
    assert [r["refined"] for r in rows] == [1.0, 0.5, 0.0]
    assert rows[0]["auc"]["30"] == pytest.approx(auc(ba, 30)) and rows[2]["auc"]["30"] == pytest.approx(auc(ff, 30))
    assert rows[1]["auc"]["30"] == pytest.approx(auc_policies(ff, ba, gate)["gate"]["30"])


def test_best_gate_threshold():
    from geocond_core.evaluation.evaluate import best_gate_threshold

    ff = np.array([1.0, 40.0, 3.0, 50.0])
    ba = np.array([2.0, 5.0, 30.0, 60.0])
    # refining only pair 1 is best; thresholds 0.6..0.9 all do exactly that: the highest wins
    gate = np.array([0.1, 0.95, 0.2, 0.55])
    assert best_gate_threshold(ff, ba, gate) == 0.9
    # a constant gate: 0.0 refines every pair (worse here), every other threshold none; the highest wins
    assert best_gate_threshold(ff, ba, np.zeros(4)) == 1.0


def test_strata_partition_the_pairs(table):
    rows = stratified_metrics(table, {"native": table["native"], "geocond": table["err_ff"]})
    for var in STRATA:
        assert sum(r["n"] for r in rows if r["variable"] == var) == len(table)
    full = [r for r in rows if r["n"] >= 5]
    assert all(r["ause_geocond"] == pytest.approx(0.0, abs=1e-12) for r in full)


def test_evaluate_and_report(tmp_path: Path, table, model):
    test = table.split("test")
    metrics = evaluate(test, model, train_table=table, max_epochs=20)
    for name in ("geocond", "native", "parallax", "inlier", "orbit", "nll", "ensemble", "mcdropout", "orbit_head"):
        assert name in metrics["ause"]
    assert "gt_head" not in metrics["ause"]  # the evaluated model is the gt-teacher head itself
    assert metrics["ause"]["geocond"] < metrics["ause"]["native"]
    assert metrics["n_pairs"] == len(test)
    paths = write_report(tmp_path / "rep", metrics, test, "synthetic", command="geocond eval x")
    saved = json.loads(paths["metrics"].read_text())
    assert saved["n_pairs"] == len(test) and set(saved["auc"]) == {"ff", "ba", "gate", "oracle"}
    assert saved["auc"]["gate"]["30"] >= max(saved["auc"]["ff"]["30"], saved["auc"]["ba"]["30"]) - 0.5
    report = paths["report"].read_text()
    assert "| geocond |" in report and "AUC@30" in report and "geocond eval x" in report
    iv = saved["intervals"]
    assert iv["n_scenes"] == len(test.scenes) and iv["n_boot"] == 1000
    for name, value in saved["ause"].items():
        lo, hi = iv["ause"][name]
        assert lo <= value <= hi, name
    for policy, row in saved["auc"].items():
        lo, hi = iv["auc"][policy]["30"]
        assert lo <= row["30"] <= hi, policy
    cmp_ = iv["comparisons"]
    assert set(cmp_) == {"ause_geocond_minus_orbit", "ause_geocond_over_native", "auc30_gate_minus_best"}
    assert cmp_["ause_geocond_minus_orbit"]["estimate"] == pytest.approx(saved["ause"]["geocond"] - saved["ause"]["orbit"])
    assert cmp_["ause_geocond_over_native"]["estimate"] == pytest.approx(saved["ause"]["geocond"] / saved["ause"]["native"])
    assert cmp_["auc30_gate_minus_best"]["estimate"] == pytest.approx(
        saved["auc"]["gate"]["30"] - max(saved["auc"]["ff"]["30"], saved["auc"]["ba"]["30"]))
    sweep = {r["threshold"]: r for r in saved["gate_sweep"]}
    assert sweep[0.0]["refined"] == 1.0 and sweep[0.0]["auc"]["30"] == pytest.approx(saved["auc"]["ba"]["30"])
    assert sweep[saved["gate_threshold"]]["auc"]["30"] == pytest.approx(saved["auc"]["gate"]["30"])
    assert "## Gate operating points" in report
    assert 0.0 < saved["input_coverage"]["inside"] <= 1.0 and "inside the range of the training pairs" in report
    assert "## Comparisons" in report and "AUSE GeoCond - orbit teacher" in report and "95% CI" in report
    for key in ("sparsification", "error_vs_parallax"):
        assert paths[key].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_scene_intervals_resample_scenes(table):
    e = table["err_ff"]
    noisy = e + np.random.default_rng(0).normal(0.0, 2.0, len(e))
    scores = {"exact": e, "noisy": noisy}
    iv = scene_intervals(table, scores, gate=None, n_boot=200)
    assert iv["ause"]["exact"] == [pytest.approx(0.0, abs=1e-12), pytest.approx(0.0, abs=1e-12)]
    lo, hi = iv["ause"]["noisy"]
    assert 0.0 < lo < ranking_metrics(e, scores)["noisy"]["ause"] < hi
    assert "gate" not in iv["auc"] and iv["comparisons"] == {}
    # one scene: nothing to resample, the bounds are unknown rather than a zero-width interval
    first = table["scene"] == table.scenes[0]
    one = table.select(first)
    iv1 = scene_intervals(one, {k: v[first] for k, v in scores.items()}, gate=np.ones(len(one)), n_boot=20)
    assert iv1["ause"]["noisy"] == [None, None] and iv1["comparisons"]["auc30_gate_minus_best"]["low"] is None


def test_evaluate_without_intervals(table, model):
    assert "intervals" not in evaluate(table.split("test"), model, n_boot=0)
    with pytest.raises(ValueError, match="n_boot"):
        evaluate(table.split("test"), model, n_boot=-1)


def test_input_coverage(table):
    from geocond_core.evaluation.evaluate import input_coverage

    train = table.split("train")
    assert input_coverage(table, train) == {"inside": 1.0, "outside": {}}
    phi = train["phi"].copy()
    phi[: len(train) // 4, 2] = phi[:, 2].max() + 1.0  # baseline beyond the training range
    shifted = PairTable({**train.columns, "phi": phi}, train.meta)
    cov = input_coverage(table, shifted)
    assert cov["inside"] == pytest.approx(1.0 - (len(train) // 4) / len(train))
    assert set(cov["outside"]) == {"baseline"}


def test_learning_curve(tmp_path: Path, table, model):
    from geocond_core.evaluation.evaluate import learning_curve

    n_train = len(table.split("train").scenes)
    cfg = TrainConfig(teacher="gt", max_epochs=15, patience=5)
    rows = learning_curve(table, table.split("test"), cfg, (2, n_train), seeds=(0, 1))
    assert [r["n_train_scenes"] for r in rows] == [2, n_train] and all(len(r["values"]) == 2 for r in rows)
    assert all(0.0 < r["mean"] < 1.0 for r in rows)
    # the error model is the same everywhere in this table: more scenes do not hurt
    assert rows[1]["mean"] <= rows[0]["mean"] + 0.02
    with pytest.raises(ValueError, match="outside 1.."):
        learning_curve(table, table.split("test"), cfg, (n_train + 1,))
    metrics = evaluate(table.split("test"), model, train_table=table, max_epochs=15, n_boot=0,
                       ablation_seeds=(0,), curve_scenes=(2,))
    assert len(metrics["learning_curve"][0]["values"]) == 1
    report = write_report(tmp_path / "lc", metrics, table.split("test"), "lc")["report"].read_text()
    assert "## Learning curve" in report and "| 2 |" in report
    with pytest.raises(ValueError, match="learning curve retrains"):
        evaluate(table.split("test"), model, n_boot=0, curve_scenes=(2,))


def test_ablation_reports_every_group(table, model):
    from geocond_core.evaluation.evaluate import ABLATION_GROUPS, run_ablation

    out = run_ablation(table, {"val": table.split("val")}, TrainConfig(teacher="gt"), seeds=(0, 1), max_epochs=15)
    assert set(out) == {"all features"} | set(ABLATION_GROUPS)
    assert out["all features"]["val"]["delta"] == 0.0
    # the error model lives in parallax: removing it hurts, removing native confidence does not
    assert out["- parallax"]["val"]["delta"] > 0.1
    assert abs(out["- native confidence"]["val"]["delta"]) < 0.05
