"""geocond_core.control.gnc: TLS weights, GNC with one threshold per factor against gtsam's GncLMOptimizer,
the failure-probability thresholds, and fuse(gnc_thresholds)."""

from __future__ import annotations

import numpy as np
import pytest
from fusion_edges import trajectory, window_edges

from geocond_core.control.fusion import GNC_CHI2, fixed_sigma_covariance, fuse
from geocond_core.control.gnc import gnc_tls, inlier_thresholds, tls_weights
from geocond_core.geometry import camera_centers
from geocond_core.geometry.alignment import ate_sim3


def test_tls_weights_are_one_below_zero_above_and_the_closed_form_between():
    c, mu = np.full(3, 4.0), 2.0
    u = np.array([mu / (mu + 1) * 4.0 - 1e-9, 3.5, (mu + 1) / mu * 4.0 + 1e-9])
    w = tls_weights(u, c, mu)
    assert w[0] == 1.0 and w[2] == 0.0
    assert w[1] == pytest.approx(np.sqrt(4.0 * mu * (mu + 1) / 3.5) - mu)
    # as mu grows the weights become the truncation itself: 1 under the threshold, 0 over it
    np.testing.assert_array_equal(tls_weights(np.array([3.9, 4.1]), np.full(2, 4.0), 1e6), [1.0, 0.0])


def _points(measured):
    """A 2-D point measured by unit-sigma priors: (make_graph, costs, initial, solve) of gnc_tls."""
    import gtsam

    noise = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    factors = [gtsam.PriorFactorPoint2(0, gtsam.Point2(*z), noise) for z in measured]

    def make_graph(w):
        g = gtsam.NonlinearFactorGraph()
        for z, wk in zip(measured, w):
            if wk > 0:
                g.add(gtsam.PriorFactorPoint2(0, gtsam.Point2(*z), gtsam.noiseModel.Isotropic.Sigma(2, 1.0 / np.sqrt(wk))))
        return g

    init = gtsam.Values()
    init.insert(0, gtsam.Point2(5.0, 5.0))
    return (make_graph, lambda v: np.array([f.error(v) for f in factors]), init,
            lambda g, v: gtsam.LevenbergMarquardtOptimizer(g, v).optimize(), factors)


def test_gnc_with_one_threshold_rejects_what_gtsams_gnc_rejects():
    import gtsam

    rng = np.random.default_rng(0)
    z = np.vstack([rng.normal(0, 1, (12, 2)), [[12.0, 0.0], [0.0, -15.0], [9.0, 9.0]]])
    make_graph, costs, init, solve, factors = _points(z)
    values, w = gnc_tls(make_graph, costs, init, np.full(len(z), GNC_CHI2), solve=solve)
    g = gtsam.NonlinearFactorGraph()
    for f in factors:
        g.add(f)
    p = gtsam.GncLMParams()
    p.setLossType(gtsam.GncLossType.TLS)
    ref = gtsam.GncLMOptimizer(g, init, p)
    ref.setInlierCostThresholds(GNC_CHI2)
    ref_values = ref.optimize()
    np.testing.assert_array_equal(w >= 0.5, np.asarray(ref.getWeights()) >= 0.5)
    assert (w[:12] == 1).all() and (w[12:] == 0).all()
    np.testing.assert_allclose(values.atPoint2(0), ref_values.atPoint2(0), atol=1e-6)


def test_a_factor_with_a_lower_threshold_is_rejected_where_the_others_would_keep_it():
    rng = np.random.default_rng(1)
    z = np.vstack([rng.normal(0, 1, (12, 2)), [[5.0, 0.0]]])  # cost ~12.5: under 16.81, over 4
    make_graph, costs, init, solve, _ = _points(z)
    _, w_uniform = gnc_tls(make_graph, costs, init, np.full(len(z), GNC_CHI2), solve=solve)
    thr = np.full(len(z), GNC_CHI2)
    thr[-1] = 4.0
    values, w = gnc_tls(make_graph, costs, init, thr, solve=solve)
    assert w_uniform[-1] == 1.0 and w[-1] == 0.0 and (w[:12] == 1).all()
    assert np.linalg.norm(values.atPoint2(0)) < 0.8
    with pytest.raises(ValueError, match="thresholds"):
        gnc_tls(make_graph, costs, init, np.zeros(len(z)), solve=solve)


def test_inlier_thresholds_shift_by_the_log_odds_of_failure():
    p = np.array([0.01, 0.01, 0.01, 0.5, 1.0, np.nan])
    c = inlier_thresholds(p, 16.0)
    assert c[0] == c[1] == c[2] == pytest.approx(16.0)  # the median odds keep the base
    assert c[3] == pytest.approx(16.0 - np.log(99.0))
    assert c[4] == pytest.approx(1.6)  # the floor, 0.1 base
    assert c[5] == 16.0
    np.testing.assert_array_equal(inlier_thresholds(np.full(3, np.nan), 16.0), 16.0)


def test_fuse_with_per_edge_thresholds_rejects_a_flipped_edge_flagged_as_likely_to_fail():
    """The same graph as test_fusion's flipped-direction case: with the uniform threshold the edge GNC
    rejects is rejected by per-edge thresholds too, and the trajectory is the same."""
    T = trajectory()
    gt = camera_centers(T)
    f, Tr, tid, _ = window_edges(T, np.random.default_rng(3), rot_noise=0.001, t_noise=0.002)
    Tr[[3, 7], :3, 3] *= -1
    cov = fixed_sigma_covariance(len(f))
    ref = fuse(f, Tr, tid, None, cov, mode="full", robust="gnc")
    ours = fuse(f, Tr, tid, None, cov, mode="full", robust="gnc", gnc_thresholds=np.full(len(f), GNC_CHI2))
    np.testing.assert_array_equal(ours.gnc_weight >= 0.5, ref.gnc_weight >= 0.5)
    assert ours.gnc_weight[7] < 0.5
    assert ate_sim3(ours.centres, gt[ours.node_ids]) == pytest.approx(ate_sim3(ref.centres, gt[ref.node_ids]), abs=1e-4)
    with pytest.raises(ValueError, match="gnc_thresholds"):
        fuse(f, Tr, tid, None, cov, mode="full", robust="gnc", gnc_thresholds=np.ones(3))
