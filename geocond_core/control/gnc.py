"""Graduated non-convexity with a truncated-least-squares loss and one inlier threshold per factor.

Yang, Antonante, Tzoumas, Carlone, "Graduated Non-Convexity for Robust Spatial Perception: From
Non-Minimal Solvers to Global Outlier Rejection", RA-L 5(2), 2020: weighted least squares solved
repeatedly while the surrogate's parameter ``mu`` grows (``mu <- 1.4 mu``), each factor's weight in
closed form from its residual. gtsam's ``GncLMOptimizer`` does the same with one threshold for every
factor (its Python binding takes no vector); here factor ``k`` has its own ``c_k``, so a back-end can
reject an edge its front-end thinks likely to fail more readily than one it trusts
(:func:`inlier_thresholds`).

Conventions as gtsam's: a factor's cost is ``u = 0.5 ||r||^2`` (``factor.error(values)``, whitened),
compared with ``c_k``; weight 1 where ``u <= mu / (mu + 1) c_k``, 0 where ``u >= (mu + 1) / mu c_k``,
``sqrt(c_k mu (mu + 1) / u) - mu`` between; a weighted factor is the factor rebuilt with its covariance
divided by the weight.
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import numpy as np

__all__ = ["gnc_tls", "tls_weights", "inlier_thresholds"]


def tls_weights(cost: np.ndarray, thresholds: np.ndarray, mu: float) -> np.ndarray:
    """TLS weights ``(K,)`` in [0, 1] of factor costs ``cost (K,)`` (``0.5 ||r||^2``) at ``mu`` (Yang et al.,
    eq. 14)."""
    u = np.asarray(cost, np.float64)
    c = np.asarray(thresholds, np.float64)
    w = np.sqrt(c * mu * (mu + 1.0) / np.maximum(u, 1e-300)) - mu
    w = np.where(u <= mu / (mu + 1.0) * c, 1.0, np.where(u >= (mu + 1.0) / mu * c, 0.0, w))
    return np.clip(w, 0.0, 1.0)


def inlier_thresholds(failure_probability: np.ndarray, base: float) -> np.ndarray:
    """Per-factor thresholds ``(K,)`` from each edge's failure probability ``p (K,)``: ``base`` at the
    median odds, shifted by the log odds ``log((1 - p) / p)`` (the cost at which an inlier and an outlier of
    prior probability ``p`` are equally likely, up to the outlier density's constant, which ``base``
    stands for); at least ``0.1 base``. NaN probabilities get ``base``."""
    p = np.clip(np.asarray(failure_probability, np.float64), 1e-6, 1.0 - 1e-6)
    odds = np.log((1.0 - p) / p)
    ok = np.isfinite(odds)
    if not ok.any():
        return np.full(len(p), float(base))
    shift = np.where(ok, odds - np.median(odds[ok]), 0.0)
    return np.maximum(base + shift, 0.1 * base)


def gnc_tls(make_graph: Callable[[np.ndarray], Any], costs: Callable[[Any], np.ndarray], initial: Any,
            thresholds: Sequence[float], *, mu_step: float = 1.4, max_iterations: int = 100,
            solve: Callable[[Any, Any], Any]) -> tuple[Any, np.ndarray]:
    """GNC-TLS over ``K`` robust factors: ``(values, weights (K,))``.

    ``make_graph(weights)``: the graph with robust factor ``k`` weighted by ``weights[k]`` (left out at 0)
    and any fixed factors at full weight; ``costs(values)``: the ``K`` robust factors' unweighted costs
    ``0.5 ||r||^2``; ``solve(graph, values)``: a least-squares solve from ``values``; ``thresholds (K,)``.
    Stops when the weights are binary (to 1e-4), after ``max_iterations`` or when no factor is above
    half its threshold after the first solve (all inliers); the weights returned are the last solve's.
    """
    c = np.asarray(thresholds, np.float64)
    if c.ndim != 1 or not len(c) or not (c > 0).all():
        raise ValueError(f"thresholds: expected a non-empty (K,) positive array, got shape {c.shape}")
    w = np.ones(len(c))
    values = solve(make_graph(w), initial)
    u = costs(values)
    over = 2.0 * u > c
    if not over.any():
        return values, w
    mu = float(np.min(c[over] / (2.0 * u[over] - c[over])))
    for _ in range(int(max_iterations)):
        w = tls_weights(u, c, mu)
        values = solve(make_graph(w), values)
        u = costs(values)
        if np.all((w < 1e-4) | (w > 1.0 - 1e-4)):
            break
        mu *= mu_step
    return values, w
