"""The offline evaluator on a synthetic table with a known error model."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from geocond_core.evaluate import (STRATA, auc_policies, evaluate, ranking_metrics, stratified_metrics,
                                   write_report)
from geocond_core.metrics import auc
from geocond_core.train import TrainConfig, train_head

sys.path.insert(0, str(Path(__file__).parent))
from synthetic_table import synthetic_table  # noqa: E402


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


def test_strata_partition_the_pairs(table):
    rows = stratified_metrics(table, {"native": table["native"], "geocond": table["err_ff"]})
    for var in STRATA:
        assert sum(r["n"] for r in rows if r["variable"] == var) == len(table)
    full = [r for r in rows if r["n"] >= 5]
    assert all(r["ause_geocond"] == pytest.approx(0.0, abs=1e-12) for r in full)


def test_evaluate_and_report(tmp_path: Path, table, model):
    test = table.split("test")
    metrics = evaluate(test, model, train_table=table, max_epochs=20)
    for name in ("geocond", "native", "parallax", "inlier", "orbit", "nll", "ensemble", "mcdropout", "gt_head"):
        assert name in metrics["ause"]
    assert metrics["ause"]["geocond"] < metrics["ause"]["native"]
    assert metrics["n_pairs"] == len(test)
    paths = write_report(tmp_path / "rep", metrics, test, "synthetic", command="geocond eval x")
    saved = json.loads(paths["metrics"].read_text())
    assert saved["n_pairs"] == len(test) and set(saved["auc"]) == {"ff", "ba", "gate", "oracle"}
    assert saved["auc"]["gate"]["30"] >= max(saved["auc"]["ff"]["30"], saved["auc"]["ba"]["30"]) - 0.5
    report = paths["report"].read_text()
    assert "| geocond |" in report and "AUC@30" in report and "geocond eval x" in report
    for key in ("sparsification", "error_vs_parallax"):
        assert paths[key].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_ablation_reports_every_group(table, model):
    from geocond_core.evaluate import ABLATION_GROUPS, run_ablation

    out = run_ablation(table, {"val": table.split("val")}, TrainConfig(teacher="gt"), seeds=(0, 1), max_epochs=15)
    assert set(out) == {"all features"} | set(ABLATION_GROUPS)
    assert out["all features"]["val"]["delta"] == 0.0
    # the error model lives in parallax: removing it hurts, removing native confidence does not
    assert out["- parallax"]["val"]["delta"] > 0.1
    assert abs(out["- native confidence"]["val"]["delta"]) < 0.05
