"""geocond_core.evaluation.covariance_consistency: NEES, coverage and gating of edge covariances."""

from __future__ import annotations

import numpy as np
import pytest

from geocond_core.control.covariance import CovarianceError
from geocond_core.evaluation import covariance_consistency as CC


def test_consistency_gates_gross_errors_and_reports_their_failure_probability():
    rng = np.random.default_rng(0)
    var = np.full((200, 5), 1e-4)
    e = rng.normal(0.0, 1e-2, (200, 5))
    e[:10, :3] = 0.2  # 10 rotation failures (20 deg), far outside their ellipsoid
    pf = np.where(np.arange(200) < 10, 0.4, 0.01)
    r = CC.consistency(e, var, failure_probability=pf)
    assert r["rotation"]["n_gross"] == 10 and r["rotation"]["gate_rejected"] == 1.0
    assert r["rotation"]["p_fail_gross"] == pytest.approx(0.4) and r["rotation"]["p_fail_others"] == pytest.approx(0.01)
    assert r["direction"]["n_gross"] == 0 and np.isnan(r["direction"]["p_fail_gross"])
    assert "p_fail_gross" not in CC.consistency(e, var)["rotation"]
    with pytest.raises(CovarianceError, match="failure_probability: expected"):
        CC.consistency(e, var, failure_probability=pf[:5])


def test_consistency_from_nees_matches_consistency_on_the_same_edges():
    rng = np.random.default_rng(1)
    var = np.exp(rng.normal(size=(300, 5)) - 8)
    e = rng.normal(size=(300, 5)) * np.sqrt(var)
    full = CC.consistency(e, var)
    nees = {b: np.sum(e[:, list(c)] ** 2 / var[:, list(c)], 1) for b, c in (("rotation", (0, 1, 2)), ("direction", (3, 4)))}
    short = CC.consistency_from_nees(nees)
    for block in ("rotation", "direction"):
        for key in ("nees_median", "coverage95", "curve"):
            assert short[block][key] == full[block][key]
        assert 0.9 < full[block]["coverage95"] <= 1.0  # drawn from the covariances themselves


def test_a_ground_truth_without_translation_has_no_direction_nees():
    """covariance_nees: a true translation shorter than 1e-9 (coinciding centres) gives a NaN direction NEES,
    which consistency_from_nees leaves out of the direction block (and its n)."""
    from geocond_core.geometry import make_se3, so3_exp

    rng = np.random.default_rng(2)
    T_true = np.stack([make_se3(so3_exp(rng.normal(size=3) * 0.2), rng.normal(size=3)) for _ in range(6)])
    T_true[:2, :3, 3] = 1e-16 * rng.normal(size=(2, 3))  # a pure rotation, up to round-off
    T_est = T_true.copy()
    T_est[:, :3, 3] = rng.normal(size=(6, 3))
    v = CC.covariance_nees(T_est, T_true, np.tile(np.eye(6) * 1e-2, (6, 1, 1)))
    assert np.isnan(v["direction"][:2]).all() and np.isfinite(v["direction"][2:]).all()
    assert np.isfinite(v["rotation"]).all()
    r = CC.consistency_from_nees(v)
    assert r["rotation"]["n"] == 6 and r["direction"]["n"] == 4
    assert r["direction"]["nees_median"] == float(np.median(v["direction"][2:]))
