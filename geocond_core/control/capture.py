"""The capture rule: request more views while a tuple's calibrated pairwise failure probabilities are
too high (paper Sec. 4.5), and its conformal threshold.

A set score aggregates the pairwise failure probabilities p_ij = P(e_ij > tau) of one tuple
(:func:`set_failure_score`, default the mean: the expected fraction of catastrophic pairs);
capture stops once it is at most a threshold (:func:`should_request_views` is the negation).
The predictor's ``CaptureRequest`` applies this rule to each tuple. Thresholds are conformal
over sequences (:func:`capture_threshold`, Learn-then-Test with a Clopper-Pearson bound).
The experiment that measures the rule is :mod:`geocond_core.experiments.capture`."""

from __future__ import annotations

from typing import Sequence

import numpy as np


__all__ = ["AGGREGATES", "BOUNDS", "set_failure_score", "should_request_views", "stopping_index", "capture_threshold", "fixed_prefix_index"]


AGGREGATES = ("mean", "max")


def set_failure_score(edge_failure_probs: Sequence[float], aggregate: str = "mean") -> float:
    """Set-level score of a tuple from its edges' calibrated failure probabilities.

    Args:
        edge_failure_probs: ``(P,)`` ``P(e_ij > tau)`` of the tuple's edges, each in [0, 1];
            NaN (edge without an estimate) counts as 1 (certain failure).
        aggregate: ``"mean"`` (expected fraction of catastrophic edges) or ``"max"`` (worst edge).

    Returns:
        The score in [0, 1]; 1 for an empty tuple (nothing is known).
    """
    p = np.asarray(edge_failure_probs, np.float64)
    if p.ndim != 1:
        raise ValueError(f"edge_failure_probs: expected shape (P,), got {p.shape}")
    if aggregate not in AGGREGATES:
        raise ValueError(f"aggregate: expected one of {AGGREGATES}, got {aggregate!r}")
    p = np.where(np.isnan(p), 1.0, p)
    if ((p < 0) | (p > 1)).any():
        raise ValueError("edge_failure_probs: values must lie in [0, 1]")
    if p.size == 0:
        return 1.0
    return float(p.mean() if aggregate == "mean" else p.max())


def should_request_views(edge_failure_probs: Sequence[float], threshold: float, *, aggregate: str = "mean",
                         min_edges: int = 1) -> bool:
    """Adaptive-capture rule: ``True`` = the tuple is not reliable enough, capture more views.

    Args:
        edge_failure_probs: ``(P,)`` calibrated ``P(e_ij > tau)`` of every edge of the current
            tuple (the predictor's ``failure_probability`` field; NaN = no estimate, counted as 1).
        threshold: stop threshold on the set score, in [0, 1] (from :func:`capture_threshold`
            on calibration sequences; ``-inf`` never stops, ``1`` always stops).
        aggregate: how edges are pooled, see :func:`set_failure_score`.
        min_edges: fewer edges than this always requests views (e.g. a single frame).

    Returns:
        ``set_failure_score(p) > threshold`` or too few edges.
    """
    if np.isnan(threshold):
        raise ValueError("threshold: NaN")
    if int(min_edges) < 0:
        raise ValueError(f"min_edges: expected >= 0, got {min_edges}")
    p = np.asarray(edge_failure_probs, np.float64)
    score = set_failure_score(p, aggregate)
    return bool(p.size < int(min_edges) or score > threshold)


def stopping_index(set_scores: np.ndarray, threshold: float) -> np.ndarray:
    """Index of the first prefix whose score is ``<= threshold`` per sequence; the last if none.

    ``set_scores``: ``(M, L)`` scores of the ``L`` prefixes of ``M`` sequences (prefix ``k`` has
    ``k + 2`` frames). Returns ``(M,)`` int64 in ``[0, L - 1]``.
    """
    s = np.asarray(set_scores, np.float64)
    if s.ndim != 2 or s.shape[1] < 1:
        raise ValueError(f"set_scores: expected shape (M, L >= 1), got {s.shape}")
    ok = s <= threshold
    ok[:, -1] = True
    return np.argmax(ok, axis=1).astype(np.int64)


BOUNDS = ("clopper-pearson", "plug-in")


def _upper(fails: int, n: int, delta: float, bound: str) -> float:
    from geocond_core.learn.calibration import clopper_pearson_upper

    if bound == "plug-in":
        return fails / n
    return float(clopper_pearson_upper(fails, n, delta))


def capture_threshold(set_scores: np.ndarray, matched: np.ndarray, alpha: float, delta: float = 0.05,
                      bound: str = "clopper-pearson") -> float:
    """Stop threshold with a finite-sample guarantee on the stopped sets (Learn-then-Test).

    Args:
        set_scores: ``(M, L)`` set scores of the ``L`` prefixes of ``M`` calibration sequences.
        matched: ``(M, L)`` bool, the prefix matches the full set (the last column is the full set).
        alpha: allowed rate of stopped sets that do not match, in (0, 1).
        delta: allowed probability that the held-out rate exceeds ``alpha``, in (0, 1).
        bound: ``"clopper-pearson"`` (the guarantee below) or ``"plug-in"`` (the calibration
            miss rate itself: no finite-sample guarantee, a diagnostic of what the score could do
            with unlimited calibration data).

    The rule "stop at the first prefix with score <= t" is applied to every calibration
    sequence; its loss is 1 when the stopped set does not match. Thresholds are tested in the
    fixed sequence ``-inf`` (always capture everything), then the distinct prefix scores in
    increasing order (earlier and earlier stops); ``H_t: risk(t) > alpha`` is rejected while the
    one-sided Clopper-Pearson bound of the calibration non-match count is ``<= alpha``. The last
    rejected ``t`` is returned (``-inf`` if none; needs at least ``log(delta) / log(1 - alpha)``
    sequences, 29 at alpha = 0.1, delta = 0.05). For exchangeable sequences the held-out
    non-match rate exceeds ``alpha`` with probability ``<= delta`` (Angelopoulos et al. 2021,
    "Learn then Test"). Prefix-level conformal thresholds do not have this guarantee, because
    the rule selects the *first* low-score prefix of each sequence.
    """
    s = np.asarray(set_scores, np.float64)
    y = np.asarray(matched, bool)
    if s.shape != y.shape or s.ndim != 2 or s.shape[1] < 2:
        raise ValueError(f"set_scores / matched: expected equal shapes (M, L >= 2), got {s.shape}, {y.shape}")
    if not np.isfinite(s).all():
        raise ValueError("set_scores: non-finite values")
    if not (0 < alpha < 1 and 0 < delta < 1):
        raise ValueError(f"alpha and delta must lie in (0, 1), got {alpha}, {delta}")
    if bound not in BOUNDS:
        raise ValueError(f"bound: expected one of {BOUNDS}, got {bound!r}")
    M = s.shape[0]
    rows = np.arange(M)
    best = float("-inf")
    for t in np.concatenate([[-np.inf], np.unique(s[:, :-1])]):
        fails = int((~y[rows, stopping_index(s, t)]).sum())
        if _upper(fails, M, delta, bound) > alpha:
            break
        best = float(t)
    return best


def fixed_prefix_index(matched: np.ndarray, alpha: float, delta: float = 0.05, bound: str = "clopper-pearson") -> int:
    """Best fixed ``N`` as a prefix index: the smallest ``k`` certified like :func:`capture_threshold`.

    Prefixes are tested from the full set downwards (fixed sequence); ``k`` is accepted while the
    Clopper-Pearson bound of the calibration non-match count of prefix ``k`` is ``<= alpha``.
    Returns the last accepted index (the full set, ``L - 1``, if none is).
    """
    y = np.asarray(matched, bool)
    if y.ndim != 2 or y.shape[1] < 1:
        raise ValueError(f"matched: expected shape (M, L), got {y.shape}")
    M, L = y.shape
    best = L - 1
    for k in range(L - 1, -1, -1):
        if _upper(int((~y[:, k]).sum()), M, delta, bound) > alpha:
            break
        best = k
    return best
