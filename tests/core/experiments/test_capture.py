"""Tests of geocond_core.experiments.capture: the stop rule, conformal stop thresholds, policy evaluation."""

from __future__ import annotations

import json

import numpy as np
import pytest

from geocond_core.learn.calibration import clopper_pearson_upper
from geocond_core.experiments.capture import (POLICIES, CaptureConfig, CaptureSequence, capture_experiment,
                                              capture_sequence_passes, evaluate_capture, score_capture_sequences)
from geocond_core.reports.capture import write_capture_report
from geocond_core.control.capture import capture_threshold, fixed_prefix_index, set_failure_score, should_request_views, stopping_index
from geocond_core.experiments.curation import fit_failure_calibration
from geocond_core.learn.train import TrainConfig, train_head
from geocond_core.pairtable import PairTable
from synthetic_table import synthetic_table


# --------------------------------------------------------------------------- the rule
def test_set_failure_score_aggregates():
    assert set_failure_score([0.1, 0.3, 0.5]) == pytest.approx(0.3)
    assert set_failure_score([0.1, 0.3, 0.5], "max") == pytest.approx(0.5)
    assert set_failure_score([0.2, np.nan]) == pytest.approx(0.6)  # NaN edge counts as a failure
    assert set_failure_score([]) == 1.0
    with pytest.raises(ValueError, match="\\[0, 1\\]"):
        set_failure_score([1.5])
    with pytest.raises(ValueError, match="aggregate"):
        set_failure_score([0.1], "median")
    with pytest.raises(ValueError, match="shape"):
        set_failure_score(np.zeros((2, 2)))


def test_should_request_views():
    p = [0.125, 0.25, 0.375]  # mean exactly 0.25
    assert not should_request_views(p, 0.3)
    assert not should_request_views(p, 0.25)  # score 0.25 <= 0.25: stop
    assert should_request_views(p, 0.2)
    assert should_request_views(p, 0.3, aggregate="max")
    assert should_request_views(p, float("-inf"))  # never stop
    assert not should_request_views(p, 1.0)
    assert should_request_views(p, 1.0, min_edges=4)  # too few edges
    assert should_request_views([], 1.0)  # nothing known: empty score is 1, but min_edges=1 asks anyway
    assert should_request_views([0.0, np.nan], 0.4)  # the unknown edge pulls the mean to 0.5
    assert isinstance(should_request_views(p, 0.2), bool)
    with pytest.raises(ValueError, match="NaN"):
        should_request_views(p, float("nan"))


def test_stopping_index_matches_brute_force():
    rng = np.random.default_rng(0)
    s = rng.random((50, 7))
    for thr in (-np.inf, 0.1, 0.3, 0.7, 1.0):
        got = stopping_index(s, thr)
        for m in range(50):
            first = next((k for k in range(6) if s[m, k] <= thr), 6)
            assert got[m] == first


def _brute_threshold(s, matched, alpha, delta, plugin=False):
    """Reference: fixed-sequence test over -inf and the sorted unique prefix scores."""
    M = s.shape[0]
    best = -np.inf
    for t in [-np.inf] + sorted(set(s[:, :-1].ravel().tolist())):
        stops = [next((k for k in range(s.shape[1] - 1) if s[m, k] <= t), s.shape[1] - 1) for m in range(M)]
        fails = sum(not matched[m, k] for m, k in enumerate(stops))
        if (fails / M if plugin else clopper_pearson_upper(fails, M, delta)) > alpha:
            break
        best = t
    return best


def test_capture_threshold_matches_fixed_sequence_reference():
    rng = np.random.default_rng(1)
    for trial in range(5):
        s = np.round(rng.random((40, 5)), 2)  # ties on purpose
        matched = rng.random((40, 5)) > 0.8 * s
        matched[:, -1] = True
        for alpha in (0.1, 0.3):
            assert capture_threshold(s, matched, alpha) == _brute_threshold(s, matched, alpha, 0.05)
            plug = capture_threshold(s, matched, alpha, bound="plug-in")
            assert plug == _brute_threshold(s, matched, alpha, 0.05, plugin=True)
            assert plug >= capture_threshold(s, matched, alpha)  # the certificate only tightens
    with pytest.raises(ValueError, match="equal shapes"):
        capture_threshold(s, matched[:, :3], 0.2)
    with pytest.raises(ValueError, match="bound"):
        capture_threshold(s, matched, 0.2, bound="hoeffding")


def test_capture_threshold_needs_enough_sequences():
    s = np.tile(np.linspace(1, 0, 6), (28, 1))
    matched = np.ones_like(s, bool)  # every prefix matches: stopping at once is safe
    assert capture_threshold(s, matched, 0.1) == -np.inf  # 28 < log(0.05) / log(0.9) = 28.4
    s29 = np.tile(np.linspace(1, 0, 6), (29, 1))
    assert capture_threshold(s29, np.ones_like(s29, bool), 0.1) == 1.0


def test_fixed_prefix_index():
    matched = np.zeros((60, 5), bool)
    matched[:, 3:] = True
    matched[:3, 3] = False  # 5% misses at prefix 3
    assert fixed_prefix_index(matched, 0.2) == 3
    assert fixed_prefix_index(matched, 0.05) == 4  # the bound on 3 misses of 60 exceeds 0.05
    assert fixed_prefix_index(matched[:10], 0.1) == 4  # too few sequences to certify anything
    assert fixed_prefix_index(matched[:10], 0.1, bound="plug-in") == 4  # 3 misses of 10 at prefix 3
    assert fixed_prefix_index(matched[10:20], 0.1, bound="plug-in") == 3  # no miss there



# --------------------------------------------------------------------------- evaluation
def _synthetic_scores(seed: int = 0, M: int = 200, L: int = 7):
    """Accuracy rises with frames at a per-sequence speed; the informative score knows it."""
    rng = np.random.default_rng(seed)
    need = rng.integers(0, L, M)  # first prefix index whose set matches the full set
    k = np.arange(L)
    acc = np.where(k[None] >= need[:, None], 80.0, 40.0)
    good = (k[None] >= need[:, None]).astype(float)
    informative = np.clip(1.0 - good + 0.05 * rng.normal(size=(M, L)), 0, 1)
    noise = rng.random((M, L))
    return {"accuracy": acc, "frames": k + 2, "geocond": informative, "geocond+native": informative,
            "native": noise, "backbone_flag": noise}


def test_evaluate_capture_orders_policies():
    sc = _synthetic_scores()
    r = evaluate_capture(sc, alpha=0.1, n_trials=10)
    assert set(r) == set(POLICIES)
    assert r["all"]["frames"] == 8 and r["all"]["match_rate"] == 1.0
    assert r["oracle"]["match_rate"] == 1.0
    for p in ("native", "fixed", "all"):  # policies that never miss cannot beat the oracle
        assert r["oracle"]["frames"] <= r[p]["frames"] + 1e-12
    # the informative score is near the oracle and keeps its promise on held-out sequences;
    # noise cannot stop early
    assert abs(r["geocond"]["frames"] - r["oracle"]["frames"]) < 0.3  # it may miss (<= alpha) and stop earlier
    assert r["geocond"]["match_rate"] >= 0.9
    assert r["native"]["frames"] > r["geocond"]["frames"] + 1.0
    assert r["native"]["match_rate"] >= 0.9
    assert r["fixed"]["frames"] == 8  # P(match at prefix k) = (k + 1) / 7 < 0.9 before the last
    assert r["backbone_flag"] == r["native"]  # the same score: the same stops


def test_evaluate_capture_leaves_out_a_policy_without_its_score():
    sc = _synthetic_scores()
    del sc["backbone_flag"]
    r = evaluate_capture(sc, alpha=0.1, n_trials=4)
    assert set(r) == set(POLICIES) - {"backbone_flag"}


@pytest.mark.parametrize("seed", range(3))
def test_capture_stop_rule_controls_the_held_out_miss_rate(seed):
    """A noisy but informative score: the certified rule misses at most alpha (+ sampling noise)."""
    rng = np.random.default_rng(seed)
    M, L = 400, 7
    need = rng.integers(0, L, M)
    good = np.arange(L)[None] >= need[:, None]
    score = np.clip(0.6 * (~good) + 0.25 * rng.random((M, L)), 0, 1)  # overlapping classes
    sc = {"accuracy": np.where(good, 80.0, 40.0), "frames": np.arange(L) + 2, "geocond": score,
          "geocond+native": score, "native": rng.random((M, L))}
    r = evaluate_capture(sc, alpha=0.1, n_trials=8, seed=seed)
    assert r["geocond"]["match_rate"] >= 0.9 - 0.02
    assert r["geocond"]["frames"] < r["all"]["frames"]


def test_evaluate_capture_slack_only_helps():
    sc = _synthetic_scores(1)
    sc["accuracy"] = sc["accuracy"] + np.linspace(0, 3, 7)[None]  # later prefixes slightly better
    strict = evaluate_capture(sc, slack=0.0, n_trials=5)
    loose = evaluate_capture(sc, slack=0.05, n_trials=5)
    assert loose["oracle"]["frames"] < strict["oracle"]["frames"]


# --------------------------------------------------------------------------- end to end
def test_capture_experiment_runs_end_to_end(tmp_path):
    table = synthetic_table()
    model = train_head(table, TrainConfig(teacher="gt", max_epochs=20, patience=5)).model
    cal = fit_failure_calibration(model, table, tau_deg=10.0)
    cfg = CaptureConfig(family="indoor", n_sequences=3, max_frames=4, width=160, height=120, n_trials=3,
                        alpha=0.2)
    res = capture_experiment(model, cal, cfg)
    assert res["n_sequences"] == 3 and res["frames"] == [2, 3, 4]
    for slack, rows in res["results"].items():
        assert rows["all"]["frames"] == 4
        for p in POLICIES:
            assert 2 <= rows[p]["frames"] <= 4 and 0 <= rows[p]["match_rate"] <= 1
    sc = res["_scores"]
    assert sc["accuracy"].shape == (3, 3) and ((sc["accuracy"] >= 0) & (sc["accuracy"] <= 100)).all()
    assert ((sc["geocond"] >= 0) & (sc["geocond"] <= 1)).all()
    paths = write_capture_report(tmp_path, res)
    assert "Best fixed N" in paths["report"].read_text() and paths["capture"].stat().st_size > 0
    assert json.loads(paths["metrics"].read_text())["n_sequences"] == 3
    # the backbone's flags reach its policy: flag every pair of the first prefixes of sequence 0
    seqs = [CaptureSequence(s.index, s.seed, s.phi, s.psi, s.errors, s.regime, [np.zeros(len(e), bool) for e in s.errors])
            for s in (capture_sequence_passes(cfg, k) for k in range(2))]
    flagged = CaptureSequence(0, 0, seqs[0].phi, seqs[0].psi, seqs[0].errors, seqs[0].regime,
                              [np.ones(len(e), bool) for e in seqs[0].errors])
    lost = (table["err_ff"] > 10.0) & (np.arange(len(table)) % 2 == 0)  # a backbone flagging half its failures
    cal = fit_failure_calibration(model, PairTable({**table.columns, "lost": lost}, table.meta), tau_deg=10.0)
    base = score_capture_sequences(seqs, model, cal)
    flag = score_capture_sequences([flagged, seqs[1]], model, cal)
    assert cal.flagged_rate > 0.9 and not np.allclose(base["backbone_flag"], base["native"])  # unflagged: own Platt
    np.testing.assert_allclose(flag["backbone_flag"][0], cal.flagged_rate)  # every pair flagged
    np.testing.assert_array_equal(flag["backbone_flag"][1], base["backbone_flag"][1])
    np.testing.assert_array_equal(flag["geocond"], base["geocond"])
