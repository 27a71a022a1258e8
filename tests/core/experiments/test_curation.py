"""Tests of geocond_core.experiments.curation: calibration metrics, Platt sources, conformal curation risk."""

from __future__ import annotations

import json

import numpy as np
import pytest

from geocond_core.learn.calibration import PlattScaler
from geocond_core.experiments.curation import calibration_metrics, calibration_table, conformal_curation, curation_experiment, fit_failure_calibration
from geocond_core.reports.curation import write_calibration_report, write_curation_report
from geocond_core.experiments.curation import _scene_split
from geocond_core.learn.train import TrainConfig, train_head
from geocond_core.pairtable import PairTable
from synthetic_table import synthetic_table


@pytest.fixture(scope="module")
def table():
    return synthetic_table()


@pytest.fixture(scope="module")
def model(table):
    return train_head(table, TrainConfig(teacher="gt", max_epochs=40, patience=10)).model


# --------------------------------------------------------------------------- metrics on known cases
def test_constant_base_rate_is_perfectly_calibrated():
    y = np.array([1, 0, 0, 1, 0, 0, 0, 1, 0, 0], bool)
    p = np.full(y.size, y.mean())
    m = calibration_metrics(p, y)
    assert m["ece"] == pytest.approx(0.0, abs=1e-12)
    assert m["brier"] == pytest.approx(0.3 * 0.7)
    assert np.isnan(m["auroc"]) or m["auroc"] == pytest.approx(0.5)  # all scores tied


def test_perfect_separator_and_inverted_scores():
    y = np.array([0, 0, 0, 1, 1], bool)
    p = np.array([0.0, 0.1, 0.2, 0.9, 1.0])
    m = calibration_metrics(p, y)
    assert m["auroc"] == 1.0
    assert calibration_metrics(1 - p, y)["auroc"] == 0.0
    assert m["brier"] == pytest.approx(np.mean((p - y) ** 2))
    # ECE by hand: bins of width 1/15: 0 -> bin 0, 0.1 -> 1, 0.2 -> 3, 0.9 -> 13, 1.0 -> last bin
    assert m["ece"] == pytest.approx((0.0 + 0.1 + 0.2 + 0.1 + 0.0) / 5)


def test_calibrated_probabilities_have_small_ece_and_known_brier():
    rng = np.random.default_rng(0)
    p = rng.random(200_000)
    y = rng.random(p.size) < p
    m = calibration_metrics(p, y, n_boot=0)
    assert m["ece"] < 0.01
    assert m["brier"] == pytest.approx(1 / 6, abs=0.003)  # E[p (1 - p)] for p ~ U(0, 1)
    mis = calibration_metrics(np.clip(p + 0.2, 0, 1), y)
    assert mis["ece"] > 0.12 and mis["brier"] > m["brier"]


def test_auroc_bootstrap_interval_brackets_estimate():
    rng = np.random.default_rng(1)
    p = rng.random(400)
    y = rng.random(400) < p
    m = calibration_metrics(p, y, n_boot=100)
    assert m["auroc_low"] <= m["auroc"] <= m["auroc_high"]


# --------------------------------------------------------------------------- Platt sources
def test_fit_failure_calibration_uses_checkpoint_only_at_its_tau(table, model):
    model.calibration = {"a": 1.5, "b": -2.0, "tau_deg": 30.0, "split": "val", "n": 7}
    try:
        cal = fit_failure_calibration(model, table)
        assert cal.tau_deg == 30.0 and cal.geocond.a == 1.5 and cal.geocond.b == -2.0
        assert cal.source["geocond"].startswith("checkpoint")
        cal2 = fit_failure_calibration(model, table, tau_deg=10.0)
        assert cal2.source["geocond"] != cal.source["geocond"]
        val = table.split("val")
        u = model.predict(val["phi"], val["psi"]).uncertainty
        ref = PlattScaler().fit(u, val["err_ff"] > 10.0)
        assert cal2.geocond.a == pytest.approx(ref.a) and cal2.geocond.b == pytest.approx(ref.b)
        ref_n = PlattScaler().fit(val["native"], val["err_ff"] > 10.0)
        assert cal2.native.a == pytest.approx(ref_n.a)
        p = cal2.probabilities(u, val["native"])
        np.testing.assert_allclose(p["fusion"], 0.5 * (p["geocond"] + p["native"]))
    finally:
        model.calibration = None


def test_fit_failure_calibration_needs_both_classes(table, model):
    with pytest.raises(ValueError, match="both failures and successes"):
        fit_failure_calibration(model, table, tau_deg=179.0)


# --------------------------------------------------------------------------- conformal curation
def _known_risk_data(seed: int, n_groups: int = 400, per_group: int = 20):
    """P(failure | s) = s with s ~ U(0, 1): the risk among s <= t is t / 2."""
    rng = np.random.default_rng(seed)
    s = rng.random(n_groups * per_group)
    fail = rng.random(s.size) < s
    err = np.where(fail, 60.0, 5.0)
    groups = np.repeat(np.arange(n_groups), per_group)
    return s, err, groups


def test_scene_split_is_group_disjoint():
    rng = np.random.default_rng(0)
    g = np.repeat(np.arange(10), 3)
    cal = _scene_split(g, 0.5, rng)
    assert set(g[cal]).isdisjoint(set(g[~cal]))
    assert len(set(g[cal])) == 5


@pytest.mark.parametrize("seed", range(4))
def test_conformal_curation_realised_risk_is_controlled(seed):
    s, err, groups = _known_risk_data(seed)
    noise = np.random.default_rng(seed + 100).random(s.size)
    res = conformal_curation({"score": s, "random": noise}, err, groups, alphas=(0.05, 0.1, 0.2), n_trials=5,
                             seed=seed)
    for a in (0.05, 0.1, 0.2):
        r = res["scores"]["score"][str(a)]
        assert r["risk_max"] <= a + 0.02, (a, r)
        assert r["risk"] <= a
        # the exact threshold t = 2 alpha keeps 2 alpha; the risk-controlling one keeps less (the
        # fixed-sequence test may stop at its first, smallest set), but something at alpha >= 0.1
        assert r["yield"] <= 2 * a + 0.01
        assert a < 0.1 or r["yield"] > 0.5 * a
        assert res["scores"]["oracle"][str(a)]["yield"] >= r["yield"]
        # an uninformative score (base rate 0.5 > alpha) cannot keep anything safely
        assert res["scores"]["random"][str(a)]["yield"] < 0.01
        assert res["scores"]["random"][str(a)]["risk_max"] <= a + 0.02


def test_conformal_curation_keeps_everything_when_failures_are_rare():
    rng = np.random.default_rng(3)
    err = np.where(rng.random(3000) < 0.02, 90.0, 1.0)
    res = conformal_curation({"flat": np.zeros(3000)}, err, np.repeat(np.arange(100), 30), alphas=(0.1,),
                             n_trials=3)
    r = res["scores"]["flat"]["0.1"]
    assert r["yield"] == 1.0 and r["risk"] == pytest.approx(0.02, abs=0.01)


def test_conformal_curation_validates_inputs():
    e = np.ones(10)
    g = np.repeat([0, 1], 5)
    with pytest.raises(ValueError, match="scores\\['x'\\]: expected shape"):
        conformal_curation({"x": np.ones(9)}, e, g)
    with pytest.raises(ValueError, match="non-finite"):
        conformal_curation({"x": np.full(10, np.nan)}, e, g)
    with pytest.raises(ValueError, match="at least 2 groups"):
        conformal_curation({"x": np.ones(10)}, e, np.zeros(10))
    with pytest.raises(ValueError, match="alphas"):
        conformal_curation({"x": np.ones(10)}, e, g, alphas=(1.5,))


# --------------------------------------------------------------------------- end to end
def test_calibration_table_and_curation_reports(table, model, tmp_path):
    cal = fit_failure_calibration(model, table, tau_deg=10.0)  # ~30% failures on the synthetic table
    res = calibration_table(model, table, {"in-domain": table.split("test"), "train": table.split("train")},
                            calibration=cal, n_boot=20)
    geo, nat = res["rows"]["in-domain"]["geocond"], res["rows"]["in-domain"]["native"]
    # the synthetic error depends on phi (seen by the head); native is noise
    assert geo["auroc"] > 0.85 and 0.3 < nat["auroc"] < 0.7
    assert geo["brier"] < nat["brier"]
    paths = write_calibration_report(tmp_path / "cal", res)
    assert json.loads(paths["metrics"].read_text())["rows"]["in-domain"]["geocond"]["n"] == len(table.split("test"))
    assert paths["reliability"].stat().st_size > 0 and "| in-domain" in paths["report"].read_text()

    cur = curation_experiment(model, table, table.split("test"), n_trials=4, calibration=cal)
    for a in ("0.05", "0.1", "0.2"):
        for s in ("native", "geocond", "oracle"):
            assert 0.0 <= cur["scores"][s][a]["yield"] <= 1.0
        assert cur["scores"]["geocond"][a]["yield"] >= cur["scores"]["native"][a]["yield"]
    paths = write_curation_report(tmp_path / "cur", cur)
    assert "GeoCond / native" in paths["report"].read_text() and paths["curation"].stat().st_size > 0
    assert set(json.loads(paths["metrics"].read_text())["scores"]) == {"native", "backbone_flag", "geocond", "oracle"}
    # nothing is flagged on the synthetic table: the backbone's signals are its native score
    np.testing.assert_array_equal(cal.probabilities(np.zeros(3), np.array([0.1, 0.5, 0.9]), np.zeros(3, bool))
                                  ["backbone_flag"], cal.native.predict_proba(np.array([0.1, 0.5, 0.9])))
    assert "unflagged" not in res["rows"]["in-domain"] and "unflagged" not in cur


def _flag_failures(t, rate: float, seed: int):
    """``t`` with ``lost`` set on a random ``rate`` of its catastrophic (> 10 deg) pairs."""
    rng = np.random.default_rng(seed)
    lost = (t["err_ff"] > 10.0) & (rng.random(len(t)) < rate)
    return PairTable({**t.columns, "lost": lost}, t.meta)


def test_backbone_flag_baseline_and_the_unflagged_pairs(table, model, tmp_path):
    """A backbone that flags half of its failures: its own signal beats native confidence, and both
    tables report the unflagged pairs apart (where GeoCond still separates what the flag missed)."""
    flagged = _flag_failures(table, 0.5, 0)
    cal = fit_failure_calibration(model, flagged, tau_deg=10.0)
    assert cal.unflagged_native is not None and cal.flagged_rate > 0.9  # flagged pairs all fail (smoothed)
    test = flagged.split("test")
    res = calibration_table(model, flagged, {"in-domain": test}, calibration=cal, n_boot=0)
    row = res["rows"]["in-domain"]
    assert row["n_flagged"] == int(test["lost"].sum()) > 0
    assert row["backbone_flag"]["auroc"] > row["native"]["auroc"] + 0.1
    un = row["unflagged"]
    assert un["geocond"]["n"] == len(test) - row["n_flagged"] and un["geocond"]["auroc"] > 0.8
    text = write_calibration_report(tmp_path / "cal", res)["report"].read_text()
    assert "| in-domain (indoor), unflagged |" in text and "backbone_flag" in text
    cur = curation_experiment(model, flagged, test, n_trials=4, calibration=cal)
    assert cur["n_flagged"] == row["n_flagged"] and set(cur["unflagged"]["scores"]) == {"native", "geocond", "oracle"}
    assert cur["unflagged"]["n_pairs"] == len(test) - row["n_flagged"]
    assert "did not flag" in write_curation_report(tmp_path / "cur", cur)["report"].read_text()
