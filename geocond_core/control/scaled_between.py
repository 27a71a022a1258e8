"""A relative-pose factor whose translation is known up to a scale that is itself a variable (gtsam).

A feed-forward backbone gives each tuple's relative poses in a scale of its own. The factor on
world-from-camera poses ``P_i, P_j`` and the tuple's log-scale ``lambda`` (``s = exp(lambda) > 0``)
compares the measured ``T_m = (R_m, t_m)`` (``j_from_i``, tuple units) with the predicted relative
pose expressed in tuple units::

    X = P_j^-1 P_i = (R_X, t_X),    X' = (R_X, t_X / s),    e = Log(T_m^-1 X')   (gtsam order: rot, trans)

so its noise model is the edge's published covariance as it is (tuple units, permuted to gtsam's
order: :func:`geocond_core.control.covariance.to_gtsam_order`); at ``s`` fixed it is gtsam's
``BetweenFactorPose3(j, i, (R_m, s t_m))`` with the translation block of the covariance times
``s^2``. Jacobians (right perturbations ``P Exp(d)``, ``J = Jr^-1(e)`` = ``Pose3.LogmapDerivative``,
``S = diag(I, I / s)``; Barfoot, *State Estimation for Robotics*, Sec. 7.1.8)::

    de/d(d_i) = J S,    de/d(d_j) = -J S Ad(X^-1),    de/d(lambda) = J (0, -R_X^T t_X / s)

(``tests/core/control/test_scaled_between.py`` checks them against finite differences).
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["scaled_between_error", "scaled_between_factor"]


def scaled_between_error(T_m: Any, P_j: Any, P_i: Any, log_scale: float,
                         want_jacobians: bool = False) -> tuple[np.ndarray, list[np.ndarray] | None]:
    """Error ``e (6,)`` (gtsam order) of the measurement ``T_m`` (``(4, 4)`` or a ``gtsam.Pose3``) at
    ``gtsam.Pose3`` ``P_j, P_i`` and ``log_scale``; with ``want_jacobians`` also
    ``[de/dP_j (6,6), de/dP_i (6,6), de/dlambda (6,1)]``."""
    import gtsam

    # an overshooting Gauss-Newton step may try an absurd scale: the error is then not finite, which
    # fusion._gauss_newton takes as a failed step (no overflow warnings needed)
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        s = float(np.exp(log_scale))
        X = P_j.between(P_i)
        t_x = np.asarray(X.translation(), np.float64)
        Xs = gtsam.Pose3(X.rotation(), t_x / s)
        H = (T_m if isinstance(T_m, gtsam.Pose3) else gtsam.Pose3(np.asarray(T_m, np.float64))).between(Xs)
        e = np.asarray(gtsam.Pose3.Logmap(H), np.float64)
        if not want_jacobians:
            return e, None
        J = np.asarray(gtsam.Pose3.LogmapDerivative(H), np.float64)
        JS = J * np.array([1.0, 1.0, 1.0, 1.0 / s, 1.0 / s, 1.0 / s])  # J @ diag(S)
        R_x = np.asarray(X.rotation().matrix(), np.float64)
        d_lambda = J @ np.concatenate([np.zeros(3), -R_x.T @ t_x / s])
        return e, [-JS @ np.asarray(X.inverse().AdjointMap(), np.float64), JS, d_lambda[:, None]]


def scaled_between_factor(key_j: int, key_i: int, key_scale: int, T_m: np.ndarray, covariance_gtsam: np.ndarray) -> Any:
    """``gtsam.CustomFactor`` on ``(P_j, P_i, lambda)`` with the error above and the Gaussian noise model
    of ``covariance_gtsam (6, 6)`` (gtsam order, tuple units)."""
    import gtsam

    T_m = gtsam.Pose3(np.array(T_m, np.float64))  # built once: the error runs at every linearisation
    noise = gtsam.noiseModel.Gaussian.Covariance(np.asarray(covariance_gtsam, np.float64))

    def error(this: Any, values: Any, jacobians: Any) -> np.ndarray:
        keys = this.keys()
        e, H = scaled_between_error(T_m, values.atPose3(keys[0]), values.atPose3(keys[1]), values.atDouble(keys[2]),
                                    jacobians is not None)
        if H is not None:
            for k in range(3):
                jacobians[k] = H[k]
        return e

    return gtsam.CustomFactor(noise, [int(key_j), int(key_i), int(key_scale)], error)
