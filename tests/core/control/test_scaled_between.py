"""geocond_core.control.scaled_between: the relative-pose factor with the tuple's log-scale a variable."""

from __future__ import annotations

import numpy as np

from geocond_core.control.scaled_between import scaled_between_error, scaled_between_factor
from geocond_core.geometry import make_se3, so3_exp


def _pose(rng):
    import gtsam

    return gtsam.Pose3(make_se3(so3_exp(rng.normal(size=3)), rng.normal(size=3)))


def test_jacobians_match_finite_differences():
    import gtsam

    rng = np.random.default_rng(0)
    P_j, P_i = _pose(rng), _pose(rng)
    T_m = make_se3(so3_exp(rng.normal(size=3)), rng.normal(size=3))
    lam = 0.4
    e0, H = scaled_between_error(T_m, P_j, P_i, lam, want_jacobians=True)
    eps = 1e-6
    for k, P in enumerate((P_j, P_i)):
        num = np.zeros((6, 6))
        for a in range(6):
            d = np.zeros(6)
            d[a] = eps
            Pp = P.retract(d)
            args = (Pp, P_i) if k == 0 else (P_j, Pp)
            num[:, a] = (scaled_between_error(T_m, *args, lam)[0] - e0) / eps
        np.testing.assert_allclose(H[k], num, atol=1e-5)
    num = (scaled_between_error(T_m, P_j, P_i, lam + eps)[0] - e0) / eps
    np.testing.assert_allclose(H[2][:, 0], num, atol=1e-5)
    # at the true scale the error vanishes, and at a fixed scale it is BetweenFactorPose3's
    X = P_j.between(P_i).matrix()
    T_true = X.copy()
    T_true[:3, 3] /= np.exp(lam)
    assert np.abs(scaled_between_error(T_true, P_j, P_i, lam)[0]).max() < 1e-9
    T_s = T_m.copy()
    T_s[:3, 3] *= np.exp(lam)
    ref = gtsam.BetweenFactorPose3(0, 1, gtsam.Pose3(T_s), gtsam.noiseModel.Unit.Create(6))
    v = gtsam.Values()
    v.insert(0, P_j), v.insert(1, P_i)
    e_ref = ref.unwhitenedError(v)
    e = scaled_between_error(T_m, P_j, P_i, lam)[0]
    np.testing.assert_allclose(e[:3], e_ref[:3], atol=1e-9)  # the translation error is in tuple units
    np.testing.assert_allclose(e[3:] * np.exp(lam), e_ref[3:], atol=1e-9)


def test_factor_in_a_graph_recovers_the_scale():
    import gtsam

    rng = np.random.default_rng(1)
    P0, P1 = _pose(rng), _pose(rng)
    X = P0.between(P1).matrix()
    T_m = X.copy()
    T_m[:3, 3] /= 2.5  # the tuple's units: true scale 2.5
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorPose3(0, P0, gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    g.add(gtsam.PriorFactorPose3(1, P1, gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    g.add(scaled_between_factor(0, 1, 2, T_m, np.eye(6) * 1e-4))
    v = gtsam.Values()
    v.insert(0, P0), v.insert(1, P1), v.insert(2, 0.0)
    out = gtsam.LevenbergMarquardtOptimizer(g, v, gtsam.LevenbergMarquardtParams()).optimize()
    np.testing.assert_allclose(np.exp(out.atDouble(2)), 2.5, rtol=1e-6)
