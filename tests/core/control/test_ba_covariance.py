"""geocond_core.control.ba_covariance: bundle adjustment's tangent mapped to the edge covariance's variances."""

from __future__ import annotations

import numpy as np
import pytest

from geocond_core.control import ba_covariance as B
from geocond_core.control import covariance as C
from geocond_core.geometry import make_se3, so3_exp


def test_ba_variances_are_the_model_parametrisation_of_the_colmap_tangent():
    """Errors drawn in BA's tangent (R_est = Exp(d) R_true, t_est = t_true + dt, camera-j axes) have, in the
    model's parametrisation (error_vectors: phi in camera-i axes, direction tangent at t_est), the variances
    ba_variances gives."""
    rng = np.random.default_rng(5)
    T_true = make_se3(so3_exp(np.array([0.1, -0.4, 0.2])), np.array([0.4, -0.1, 0.9]))
    A = rng.normal(size=(6, 6)) * np.r_[1e-3, 2e-3, 5e-4, 1e-2, 3e-2, 2e-2][:, None]
    cov = A @ A.T
    n = 20000
    xs = rng.multivariate_normal(np.zeros(6), cov, size=n)
    T_est = np.stack([make_se3(so3_exp(x[:3]) @ T_true[:3, :3], T_true[:3, 3] + x[3:]) for x in xs])
    phi, delta = C.error_vectors(T_est, np.repeat(T_true[None], n, 0))
    var = B.ba_variances(np.repeat(cov[None], n, 0), T_est)
    np.testing.assert_allclose(np.var(phi, axis=0), var[:, :3].mean(0), rtol=0.05)
    np.testing.assert_allclose(np.var(delta, axis=0), var[:, 3:].mean(0), rtol=0.08)
    # the free scale of a tuple (variance along t) does not reach the direction block
    t = T_est[0, :3, 3]
    along = cov + 1e6 * np.pad(np.outer(t, t), ((3, 0), (3, 0)))
    np.testing.assert_allclose(B.ba_variances(along[None], T_est[:1])[0, 3:], B.ba_variances(cov[None], T_est[:1])[0, 3:],
                               rtol=1e-6)
    with pytest.raises(C.CovarianceError, match="rel_cov"):
        B.ba_variances(np.zeros((2, 3, 3)), T_est[:2])
    out = B.pair_ba_variances(None, np.array([[0, 1]]), T_est[:1])
    assert out.shape == (1, 5) and np.isnan(out).all()
