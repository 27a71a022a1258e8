"""Tests of geocond_core.learn.calibration: Platt scaling recovery and the conformal risk guarantee."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import expit
from scipy.stats import beta

from geocond_core.learn.calibration import PlattScaler, clopper_pearson_upper, conformal_threshold


def test_platt_recovers_logistic_parameters():
    rng = np.random.default_rng(0)
    for a, b in [(2.0, -1.0), (-0.7, 0.5), (5.0, 3.0)]:
        s = rng.normal(1.0, 1.5, 40000)
        y = rng.random(s.size) < expit(a * s + b)
        cal = PlattScaler().fit(s, y)
        assert cal.converged
        assert cal.a == pytest.approx(a, abs=0.08 * max(1, abs(a)))
        assert cal.b == pytest.approx(b, abs=0.08 * max(1, abs(b)))
        p = cal.predict_proba(s)
        assert p.min() >= 0 and p.max() <= 1
        np.testing.assert_allclose(p, expit(cal.a * s + cal.b))


def test_platt_is_the_mle():
    rng = np.random.default_rng(1)
    s = rng.normal(size=300)
    y = rng.random(300) < expit(1.3 * s - 0.2)
    cal = PlattScaler(l2=0.0).fit(s, y)

    def nll(a, b):
        f = a * s + b
        return np.sum(np.logaddexp(0, f) - y * f)

    best = nll(cal.a, cal.b)
    for da, db in [(1e-3, 0), (-1e-3, 0), (0, 1e-3), (0, -1e-3)]:
        assert nll(cal.a + da, cal.b + db) > best


def test_platt_separable_data_stays_finite_and_monotone():
    s = np.linspace(-1, 1, 50)
    y = s > 0
    cal = PlattScaler().fit(s, y)
    assert np.isfinite(cal.a) and np.isfinite(cal.b) and cal.a > 0
    p = cal.predict_proba(s)
    assert np.all(np.diff(p) >= 0) and p[0] < 0.05 and p[-1] > 0.95


def test_platt_prior_correction_serialisation_and_errors():
    rng = np.random.default_rng(2)
    s = rng.normal(size=200)
    y = rng.random(200) < expit(s)
    plain = PlattScaler().fit(s, y)
    smooth = PlattScaler(prior_correction=True).fit(s, y)
    assert abs(smooth.a) < abs(plain.a)  # smoothed targets shrink the slope
    back = PlattScaler.from_dict(plain.to_dict())
    np.testing.assert_array_equal(back.predict_proba(s), plain.predict_proba(s))
    with pytest.raises(RuntimeError, match="fit"):
        PlattScaler().predict_proba(s)
    with pytest.raises(ValueError, match="labels"):
        PlattScaler().fit(s, np.full(200, 2))
    with pytest.raises(ValueError, match="scores: non-finite"):
        PlattScaler().fit([np.nan, 1.0], [0, 1])
    with pytest.raises(ValueError, match="from_dict"):
        PlattScaler.from_dict({"a": 1.0})


def test_clopper_pearson_upper():
    assert clopper_pearson_upper(0, 10, 0.05) == pytest.approx(1 - 0.05 ** (1 / 10))
    assert clopper_pearson_upper(3, 20, 0.1) == pytest.approx(beta.ppf(0.9, 4, 17))
    assert clopper_pearson_upper(5, 5, 0.05) == 1.0


def _draw(rng, n, p_max=0.6):
    s = rng.random(n)
    return s, rng.random(n) < p_max * s**2  # failure probability grows with the score


def test_conformal_threshold_controls_failure_rate_on_fresh_draws():
    # Calibration n = 500, fresh draws n = 5000. The guarantee is on the *population* failure
    # rate among kept items, P(risk > alpha) <= delta; a realised rate on a finite fresh draw
    # adds sampling noise, so the ">= 95 % of trials" check runs at delta = 0.02. The exact
    # population risk of this model, risk(t) = 0.2 t^2, checks the delta = 0.05 guarantee itself.
    alpha = 0.1
    ok, exact_violations, kept = 0, 0, []
    for seed in range(200):
        rng = np.random.default_rng(seed)
        s, f = _draw(rng, 500)
        t = conformal_threshold(s, f, alpha, delta=0.02)
        s2, f2 = _draw(rng, 5000)
        keep = s2 <= t
        rate = f2[keep].mean() if keep.any() else 0.0
        ok += rate <= alpha
        kept.append(keep.mean())
        t5 = conformal_threshold(s, f, alpha, delta=0.05)
        exact_violations += np.isfinite(t5) and 0.2 * min(t5, 1.0) ** 2 > alpha
    assert ok >= 190  # >= 95 % of 200 trials
    assert exact_violations <= 16  # 5 % of 200 plus two binomial standard deviations
    # and it is not vacuous: the oracle keeps s <= sqrt(0.5), 71 % of the items
    assert np.mean(kept) > 0.4


def test_conformal_threshold_formula_by_brute_force():
    rng = np.random.default_rng(3)
    s = np.round(rng.random(300), 2)  # ties
    f = rng.random(300) < 0.3 * s**2
    alpha, delta = 0.1, 0.1
    t = conformal_threshold(s, f, alpha, delta)
    # reference: walk over distinct thresholds in increasing order (fixed-sequence testing)
    best = -np.inf
    for v in np.unique(s):
        k = int(np.sum(s <= v))
        if 1 - delta ** (1 / k) > alpha:
            continue  # too small to ever pass: not part of the sequence
        F = int(np.sum(f[s <= v]))
        U = 1.0 if F == k else beta.ppf(1 - delta, F + 1, k - F)
        if U > alpha:
            break
        best = v
    assert t == best and np.isfinite(t)


def test_conformal_threshold_edge_cases():
    assert conformal_threshold(np.arange(10.0), np.zeros(10), 0.1) == -np.inf  # too few items
    assert conformal_threshold(np.arange(100.0), np.zeros(100), 0.1) == 99.0  # no failures: keep all
    assert conformal_threshold(np.arange(100.0), np.ones(100), 0.1) == -np.inf
    assert conformal_threshold(np.ones(100), np.zeros(100), 0.1) == 1.0  # one tied block
    f = np.zeros(100, bool)
    f[0] = True
    f[5:] = True  # early failure stops the sequence
    assert conformal_threshold(np.arange(100.0), f, 0.2) == -np.inf
    with pytest.raises(ValueError, match="alpha"):
        conformal_threshold([0.1, 0.2], [0, 1], 1.5)
    with pytest.raises(ValueError, match="delta"):
        conformal_threshold([0.1, 0.2], [0, 1], 0.1, delta=0.0)
    with pytest.raises(ValueError, match="failures"):
        conformal_threshold([0.1, 0.2], [0, 1, 1], 0.1)
