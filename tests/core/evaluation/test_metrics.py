"""Tests of geocond_core.metrics against brute-force references and known values."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import spearmanr

from geocond_core import metrics as m


# --------------------------------------------------------------------------- brute force
def bf_kept_mean(errors, scores, f):
    n = len(errors)
    order = sorted(range(n), key=lambda i: (-scores[i], i))  # highest score first, stable
    k = min(int(np.floor(f * n + 1e-9)), n - 1)
    kept = [errors[i] for i in order[k:]]
    return sum(kept) / len(kept)


def bf_ause(errors, scores, max_f=0.9, steps=20000):
    # midpoint Riemann sum of the step functions
    fs = (np.arange(steps) + 0.5) / steps * max_f
    d = [bf_kept_mean(errors, scores, f) - bf_kept_mean(errors, errors, f) for f in fs]
    return float(np.mean(d) * max_f / bf_kept_mean(errors, scores, 0.0))


def bf_auroc(y, s):
    pos = [s[i] for i in range(len(y)) if y[i]]
    neg = [s[i] for i in range(len(y)) if not y[i]]
    tot = sum((p > q) + 0.5 * (p == q) for p in pos for q in neg)
    return tot / (len(pos) * len(neg))


def bf_ece(p, y, B):
    tot = 0.0
    for b in range(B):
        lo, hi = b / B, (b + 1) / B
        idx = [i for i in range(len(p)) if (lo <= p[i] < hi) or (b == B - 1 and p[i] == 1.0)]
        if idx:
            tot += len(idx) / len(p) * abs(np.mean([y[i] for i in idx]) - np.mean([p[i] for i in idx]))
    return tot


def loftr_pose_auc(errors, thresholds):
    """Literal transcription of SuperGlue / LoFTR ``pose_auc``."""
    sort_idx = np.argsort(errors)
    errors = np.array(errors.copy())[sort_idx]
    recall = (np.arange(len(errors)) + 1) / len(errors)
    errors = np.r_[0.0, errors]
    recall = np.r_[0.0, recall]
    aucs = []
    for t in thresholds:
        last_index = np.searchsorted(errors, t)
        r = np.r_[recall[:last_index], recall[last_index - 1]]
        e = np.r_[errors[:last_index], t]
        aucs.append(np.trapezoid(r, x=e) / t)
    return np.array(aucs) * 100


# --------------------------------------------------------------------------- sparsification / AUSE
def test_sparsification_curve_matches_brute_force_with_ties():
    rng = np.random.default_rng(0)
    e = rng.gamma(2.0, 3.0, 37)
    s = np.round(rng.random(37) * 5)  # many ties
    f = np.array([0.0, 0.1, 0.25, 0.5, 0.73, 0.9, 0.99])
    ff, S = m.sparsification_curve(e, s, f)
    np.testing.assert_array_equal(ff, f)
    np.testing.assert_allclose(S, [bf_kept_mean(list(e), list(s), x) for x in f], rtol=1e-12)
    # ties broken stably: the first of equal scores is removed first
    _, S2 = m.sparsification_curve([5.0, 1.0], [1.0, 1.0], [0.5])
    assert S2[0] == 1.0
    f_def, S_def = m.sparsification_curve(e, s)
    assert f_def.size == 100 and S_def[0] == pytest.approx(e.mean())


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_ause_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    n = 23 + seed
    e = rng.gamma(1.5, 2.0, n)
    s = e + rng.normal(0, 2.0, n)
    assert m.ause(e, s) == pytest.approx(bf_ause(list(e), list(s)), abs=2e-4)
    grid = np.linspace(0, 0.9, 91)
    Su = np.array([bf_kept_mean(list(e), list(s), f) for f in grid])
    So = np.array([bf_kept_mean(list(e), list(e), f) for f in grid])
    assert m.ause(e, s, grid=grid) == pytest.approx(np.trapezoid(Su - So, grid) / Su[0], rel=1e-12)


def test_ause_known_values_and_ordering():
    # errors (0, 1), the low-error item scored as most uncertain: S_u = 0.5 on [0, .5), 1 after;
    # S_o = 0.5 then 0. Integral over [0, 0.9] = 0.4, divided by S_u(0) = 0.5 -> 0.8.
    assert m.ause([0.0, 1.0], [1.0, 0.0]) == pytest.approx(0.8)
    rng = np.random.default_rng(4)
    e = rng.gamma(2.0, 2.0, 500)
    assert m.ause(e, e) == 0.0  # oracle
    assert m.ause(e, 3 * e + 1) == pytest.approx(0.0, abs=1e-15)  # any monotone map of it
    rand = np.mean([m.ause(e, rng.random(500)) for _ in range(5)])
    good = m.ause(e, e + rng.normal(0, 0.5, 500))
    assert 0 < good < rand
    assert m.ause(e, -e) > rand  # anti-oracle is worst
    assert m.ause(np.zeros(10), rng.random(10)) == 0.0
    assert m.ause(e, e, max_fraction=0.5) == 0.0


# --------------------------------------------------------------------------- AUC
def test_auc_integer_definition():
    assert m.auc(np.zeros(10), 5) == 100.0
    assert m.auc(np.full(4, np.inf), 30) == 0.0
    rng = np.random.default_rng(5)
    e = rng.gamma(2.0, 5.0, 300)
    for tau in (5, 10, 20, 30):
        ref = 100 * np.mean([np.mean(e <= t) for t in range(1, tau + 1)])
        assert m.auc(e, tau) == pytest.approx(ref, rel=1e-12)
    np.testing.assert_allclose(m.auc(e, [5, 10]), [m.auc(e, 5), m.auc(e, 10)])
    # errors exactly on a threshold count as successes
    assert m.auc(np.array([1.0, 2.0]), 2) == pytest.approx(100 * (0.5 + 1.0) / 2)


def test_auc_trapezoid_matches_loftr_and_differs_from_integer():
    rng = np.random.default_rng(6)
    e = rng.gamma(2.0, 5.0, 300)
    np.testing.assert_allclose(m.auc(e, [5, 10, 20], method="trapezoid"), loftr_pose_auc(e, [5, 10, 20]), rtol=1e-12)
    assert m.auc([0.5], 1, method="trapezoid") == pytest.approx(75.0)
    assert m.auc([0.5], 1) == 100.0  # not interchangeable
    assert m.auc(np.zeros(5), 10, method="trapezoid") == pytest.approx(100.0)


# --------------------------------------------------------------------------- rank / calibration scores
def test_spearman_matches_scipy():
    rng = np.random.default_rng(7)
    x = rng.normal(size=200)
    y = x + rng.normal(size=200)
    y[:20] = np.round(y[:20])  # ties
    assert m.spearman(x, y) == pytest.approx(spearmanr(x, y).statistic, rel=1e-12)
    assert m.spearman(x, x**3) == pytest.approx(1.0)
    assert m.spearman(x, -x) == pytest.approx(-1.0)
    assert np.isnan(m.spearman(x, np.ones(200)))


def test_auroc_matches_pair_counting():
    rng = np.random.default_rng(8)
    y = rng.random(80) < 0.3
    s = np.round(rng.normal(size=80) + y, 1)  # ties
    assert m.auroc(y, s) == pytest.approx(bf_auroc(list(y), list(s)), rel=1e-12)
    assert m.auroc([0, 0, 1, 1], [0.1, 0.2, 0.3, 0.4]) == 1.0
    assert m.auroc([0, 0, 1, 1], [0.4, 0.3, 0.2, 0.1]) == 0.0
    assert m.auroc([0, 1], [0.5, 0.5]) == 0.5
    assert np.isnan(m.auroc([1, 1, 1], [0.1, 0.2, 0.3]))


def test_ece_and_brier():
    rng = np.random.default_rng(9)
    p = rng.random(300)
    p[:3] = [0.0, 1.0, 1 / 15]  # bin edges
    y = rng.random(300) < p
    assert m.ece(p, y) == pytest.approx(bf_ece(list(p), list(y), 15), rel=1e-12)
    assert m.ece(p, y, n_bins=7) == pytest.approx(bf_ece(list(p), list(y), 7), rel=1e-12)
    big = rng.random(200000)
    assert m.ece(big, rng.random(200000) < big) < 0.01  # calibrated
    assert m.ece(np.full(100, 0.9), np.zeros(100)) == pytest.approx(0.9)
    assert m.brier(p, y) == pytest.approx(np.mean((p - y) ** 2))
    assert m.brier([1.0, 0.0], [1, 0]) == 0.0 and m.brier([0.5], [1]) == 0.25


def test_bootstrap_ci():
    rng = np.random.default_rng(10)
    x = rng.normal(3.0, 2.0, 400)
    ci = m.bootstrap_ci(np.mean, x, n_boot=2000, seed=1)
    assert ci.estimate == pytest.approx(x.mean())
    assert ci.low < ci.estimate < ci.high
    half = 1.96 * x.std() / np.sqrt(x.size)
    assert (ci.high - ci.low) / 2 == pytest.approx(half, rel=0.1)
    assert m.bootstrap_ci(np.mean, x, n_boot=200, seed=1) == m.bootstrap_ci(np.mean, x, n_boot=200, seed=1)
    e = rng.gamma(2, 2, 100)
    ci2 = m.bootstrap_ci(lambda a, b: m.ause(a, b), e, e + rng.normal(0, 1, 100), n_boot=100)
    assert ci2.low <= ci2.estimate <= ci2.high


def test_cluster_bootstrap_resamples_whole_clusters():
    rng = np.random.default_rng(3)
    # 40 clusters of 25 items; each cluster has its own offset, so items are strongly correlated
    offsets = rng.normal(0.0, 1.0, 40)
    labels = np.repeat(np.arange(40), 25)
    x = offsets[labels] + rng.normal(0.0, 0.1, labels.size)
    stats = {"mean": lambda r: float(x[r].mean()), "twice": lambda r: float(2 * x[r].mean())}
    ci = m.cluster_bootstrap_ci(stats, labels, n_boot=2000, seed=1)
    assert ci["mean"].estimate == pytest.approx(x.mean())
    # the interval reflects 40 independent clusters, not 1000 independent items
    cluster_half = 1.96 * offsets.std() / np.sqrt(40)
    assert (ci["mean"].high - ci["mean"].low) / 2 == pytest.approx(cluster_half, rel=0.2)
    naive = m.bootstrap_ci(np.mean, x, n_boot=500, seed=1)
    assert (naive.high - naive.low) < 0.3 * (ci["mean"].high - ci["mean"].low)
    # all statistics see the same replicates
    assert ci["twice"].low == pytest.approx(2 * ci["mean"].low) and ci["twice"].high == pytest.approx(2 * ci["mean"].high)
    assert m.cluster_bootstrap_ci(stats, labels, n_boot=50, seed=4) == m.cluster_bootstrap_ci(stats, labels, n_boot=50, seed=4)
    # cluster labels of any type, in any order
    shuffled = rng.permutation(labels.size)
    names = np.array([f"scene{k:03d}" for k in labels])[shuffled]
    xs = x[shuffled]
    ci_s = m.cluster_bootstrap_ci({"mean": lambda r: float(xs[r].mean())}, names, n_boot=2000, seed=1)
    assert (ci_s["mean"].high - ci_s["mean"].low) == pytest.approx(ci["mean"].high - ci["mean"].low, rel=0.15)


def test_cluster_bootstrap_single_cluster_and_errors():
    one = m.cluster_bootstrap_ci({"mean": lambda r: float(np.mean(np.arange(5.0)[r]))}, ["a"] * 5, n_boot=10)
    assert one["mean"].estimate == 2.0 and np.isnan(one["mean"].low) and np.isnan(one["mean"].high)
    nan_stat = m.cluster_bootstrap_ci({"nan": lambda r: float("nan")}, [0, 1, 2], n_boot=10)
    assert np.isnan(nan_stat["nan"].low)
    with pytest.raises(ValueError, match="clusters"):
        m.cluster_bootstrap_ci({}, [])
    with pytest.raises(ValueError, match="n_boot"):
        m.cluster_bootstrap_ci({}, [0, 1], n_boot=0)
    with pytest.raises(ValueError, match="confidence"):
        m.cluster_bootstrap_ci({}, [0, 1], confidence=1.0)


def test_validation_errors():
    with pytest.raises(ValueError, match="scores: expected length 3"):
        m.ause([1, 2, 3], [1, 2])
    with pytest.raises(ValueError, match="errors: non-finite"):
        m.ause([1, np.nan], [1, 2])
    with pytest.raises(ValueError, match="errors: must be non-negative"):
        m.ause([-1, 2], [1, 2])
    with pytest.raises(ValueError, match="max_fraction"):
        m.ause([1, 2], [1, 2], max_fraction=1.0)
    with pytest.raises(ValueError, match="grid"):
        m.ause([1, 2], [1, 2], grid=[0.0, 0.5])
    with pytest.raises(ValueError, match="fractions"):
        m.sparsification_curve([1, 2], [1, 2], [1.0])
    with pytest.raises(ValueError, match="errors_deg: non-finite"):
        m.auc([np.nan], 5)
    with pytest.raises(ValueError, match="integer"):
        m.auc([1.0], 2.5)
    with pytest.raises(ValueError, match="method"):
        m.auc([1.0], 5, method="riemann")
    with pytest.raises(ValueError, match="labels"):
        m.auroc([0, 2], [0.1, 0.2])
    with pytest.raises(ValueError, match="probs: must lie"):
        m.ece([1.2], [1])
    with pytest.raises(ValueError, match="n_bins"):
        m.ece([0.2], [1], n_bins=0)
    with pytest.raises(ValueError, match="arrays"):
        m.bootstrap_ci(np.mean, [1, 2], [1, 2, 3])
