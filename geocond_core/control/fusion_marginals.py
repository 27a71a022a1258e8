"""Uncertainty of the fused poses (step 6 of :mod:`geocond_core.control.fusion`): marginals and the global test.

* :func:`pose_covariances`: ``gtsam.Marginals`` of the joint Pose3 / log-scale graph at its solution,
  rotated from gtsam's body tangent ``(phi, rho)`` into world axes and ROS order ``(x, y, z, rx, ry, rz)``;
  where a piece's scale is unobservable, under weak priors on the tuple log-scales
  (:data:`FREE_SCALE_PRIOR_STDS`).
* :func:`variance_factor`: the a-posteriori variance factor ``sigma0^2 = chi2 / r`` of the solve, the
  whitened squared residuals of its inlier edges over their redundancy ``r`` (measurement dof, a tuple's
  edges counted as its ``n - 1`` independent poses, minus the unknowns), and the global test: where
  ``chi2`` exceeds the ``level`` quantile of chi2(r) the edges disagree with each other more than their
  covariances allow, and the marginals are scaled by ``sigma0^2`` (Foerstner & Wrobel, *Photogrammetric
  Computer Vision*, 2016, sec. 4.6; Teunissen, *Adjustment Theory*, 2000). It reveals what the edges'
  disagreement shows, not an error they share (the overlapping windows of one stream share frames, and
  so part of their errors).
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from geocond_core.control.covariance import gtsam_permutation

__all__ = ["FREE_SCALE_PRIOR_STDS", "GLOBAL_TEST_LEVEL", "pose_covariances", "variance_factor"]

#: probability level of the global test (:func:`variance_factor`)
GLOBAL_TEST_LEVEL = 0.95


#: stds of the weak log-scale priors under which step 6 takes the marginals when a piece's scale is free,
#: tried in turn (10: a factor e^10 either way, next to nothing against any tuple the edges do scale; 1
#: where edges of sub-millimetre sigmas make the system with the weaker one too ill-conditioned to factor)
FREE_SCALE_PRIOR_STDS = (10.0, 1.0)


def pose_covariances(graph: Any, values: Any, keys: dict[int, int], R_wc: dict[int, np.ndarray],
                     scale_keys: list[int]) -> tuple[dict[int, np.ndarray], float]:
    """ROS-order world-axes 6x6 marginals of the nodes ``keys`` (id -> graph key) of the joint graph at
    ``values`` (``R_wc``: id -> world-from-camera rotation ``(3, 3)``), and the std of the weak priors on
    the log-scales ``scale_keys`` (the non-gauge tuples) they needed (0: none); nodes whose marginal
    gtsam finds indeterminate are left out."""
    import gtsam

    marginals, prior = None, 0.0
    try:
        marginals = gtsam.Marginals(graph, values)
    except RuntimeError:  # gtsam's IndeterminantLinearSystemException: typically a piece whose scale is free
        for std in FREE_SCALE_PRIOR_STDS:
            held = gtsam.NonlinearFactorGraph(graph)
            weak = gtsam.noiseModel.Isotropic.Sigma(1, std)
            for k in scale_keys:
                held.add(gtsam.PriorFactorDouble(k, values.atDouble(k), weak))
            try:
                marginals, prior = gtsam.Marginals(held, values), std
                break
            except RuntimeError:
                continue
    if marginals is None:  # something else the edges barely hold: no covariance
        return {}, 0.0
    out = {}
    for n, key in keys.items():
        try:
            C = np.asarray(marginals.marginalCovariance(key))  # (phi, rho), body axes: T_wc * Exp(xi)
        except RuntimeError:  # the same exception for one node's block (the graph factored, its marginal did not)
            continue
        A = np.kron(np.eye(2), R_wc[n])  # to world axes: R dphi, R drho
        Cw = A @ C @ A.T
        out[n] = Cw[np.ix_(gtsam_permutation, gtsam_permutation)]  # its own inverse: gtsam -> ROS order
    return out, prior


def variance_factor(chi2_sum: float, frame_ids: np.ndarray, tuple_id: np.ndarray, inflation: Mapping[int, float],
                    gauge: tuple[int, int], level: float | None = GLOBAL_TEST_LEVEL) -> tuple[float, float, float]:
    """``(sigma0^2, r, scale)`` of a joint solve (see the module docstring).

    ``chi2_sum``: sum of the whitened squared errors of its inlier edges, ``frame_ids (K, 2)`` and
    ``tuple_id (K,)`` those edges, ``inflation``: tuple id -> the factor their covariances got (a tuple
    of ``E`` edges over ``n`` frames then measures ``6 (n - 1)`` dof; an edge of a tuple without one, 6),
    ``gauge``: the node and the tuple held by priors. Unknowns: 6 per other node, one log-scale per
    other tuple. ``scale``: ``sigma0^2`` where ``chi2`` exceeds chi2(r)'s ``level`` quantile, else 1
    (always 1 with ``level=None`` or ``r <= 0``; ``sigma0^2`` is NaN then).
    """
    from scipy.stats import chi2

    f = np.asarray(frame_ids, np.int64).reshape(-1, 2)
    t = np.asarray(tuple_id, np.int64).reshape(-1)
    tuples = np.unique(t)
    measured = 6.0 * sum(np.count_nonzero(t == k) / float(inflation.get(int(k), 1.0)) for k in tuples)
    nodes = set(np.unique(f).tolist()) - {int(gauge[0])}
    r = measured - 6.0 * len(nodes) - len(set(tuples.tolist()) - {int(gauge[1])})
    if r <= 0:
        return float("nan"), float(r), 1.0
    s2 = float(chi2_sum) / r
    rejected = level is not None and float(chi2_sum) > float(chi2.ppf(level, r))
    return s2, float(r), s2 if rejected else 1.0
