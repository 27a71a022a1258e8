"""Evaluation metrics of the paper: sparsification / AUSE, pose AUC, rank and calibration scores.

Definitions (binding, ``DESIGN.md`` Sec. 3; paper Sec. 3.2 and 4):

* Sparsification: ``S(f)`` is the mean error of the pairs kept after removing the fraction ``f``
  of pairs with the highest score; ``floor(f n + 1e-9)`` pairs are removed (never all of them).
  Pairs are ordered by descending score with a *stable* sort, so among equal scores the one
  that comes first in the input is removed first.
* AUSE = ``integral_0^{0.9} (S_score(f) - S_oracle(f)) df / S_score(0)``, the oracle score being
  the error itself. ``S`` is a step function of ``f``; by default the integral is computed
  exactly on it (no grid). Lower is better; 0 for the oracle.
* AUC@tau (paper, following VGGSfM): mean over integer thresholds ``t = 1..tau`` (degrees) of the
  fraction of pairs with ``e <= t``, times 100. ``method="trapezoid"`` gives the SuperGlue /
  LoFTR variant (area under the recall curve on [0, tau] / tau, times 100); the two are **not
  interchangeable** and tables must state which one they use.

All inputs are 1-D arrays of equal length ``n`` (items = image pairs).
"""

from __future__ import annotations

from typing import Callable, Mapping, NamedTuple, Sequence

import numpy as np
from scipy.stats import rankdata

__all__ = [
    "sparsification_curve",
    "ause",
    "auc",
    "spearman",
    "auroc",
    "ece",
    "brier",
    "BootstrapCI",
    "bootstrap_ci",
    "cluster_bootstrap_ci",
]


def _vec(name: str, x: object, *, n: int | None = None, allow_inf: bool = False) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D array, got shape {tuple(a.shape)}")
    if n is not None and a.shape[0] != n:
        raise ValueError(f"{name}: expected length {n}, got {a.shape[0]}")
    if np.isnan(a).any() or (not allow_inf and np.isinf(a).any()):
        raise ValueError(f"{name}: non-finite values")
    return a


def _labels(name: str, y: object, n: int) -> np.ndarray:
    a = np.asarray(y)
    if a.ndim != 1 or a.shape[0] != n:
        raise ValueError(f"{name}: expected a 1-D array of length {n}, got shape {tuple(a.shape)}")
    if a.dtype != np.bool_:
        if not np.isin(a, (0, 1)).all():
            raise ValueError(f"{name}: expected binary labels (0/1 or bool)")
    return a.astype(bool)


def _removal_order(scores: np.ndarray) -> np.ndarray:
    """Indices in removal order: descending score, stable (first occurrence removed first)."""
    return np.argsort(-scores, kind="stable")


def _kept_means(errors: np.ndarray, scores: np.ndarray) -> np.ndarray:
    """``m[k]`` = mean error after removing the ``k`` highest-score items, ``k = 0..n-1``."""
    e = errors[_removal_order(scores)]
    tail = np.cumsum(e[::-1])[::-1]  # tail[k] = sum e[k:]
    return tail / (e.size - np.arange(e.size))


def _n_removed(fractions: np.ndarray, n: int) -> np.ndarray:
    return np.minimum(np.floor(fractions * n + 1e-9).astype(np.int64), n - 1)


def sparsification_curve(
    errors: Sequence[float], scores: Sequence[float], fractions: Sequence[float] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Sparsification curve ``S(f)`` = mean error of the pairs kept after removing fraction ``f``.

    Args:
        errors: ``(n,)`` finite errors (e.g. degrees).
        scores: ``(n,)`` finite uncertainty scores (higher = removed first).
        fractions: fractions in [0, 1); default ``0, 0.01, ..., 0.99``.

    Returns:
        ``(fractions, S)`` as float64 arrays. ``floor(f n + 1e-9)`` items are removed, at most
        ``n - 1``; ties in ``scores`` are broken stably (see module docstring).
    """
    e = _vec("errors", errors)
    if e.size == 0:
        raise ValueError("errors: empty")
    s = _vec("scores", scores, n=e.size)
    f = np.arange(100) / 100.0 if fractions is None else _vec("fractions", fractions)
    if f.size and (f.min() < 0 or f.max() >= 1):
        raise ValueError("fractions: must lie in [0, 1)")
    return f, _kept_means(e, s)[_n_removed(f, e.size)]


def _step_integral(m: np.ndarray, n: int, upper: float) -> float:
    """Exact ``integral_0^upper m[floor(f n)] df`` of the step function (k removed on [k/n, (k+1)/n))."""
    k = np.arange(n)
    lo = k / n
    hi = np.minimum((k + 1) / n, upper)
    w = np.clip(hi - lo, 0.0, None)
    return float(np.sum(w * m[np.minimum(k, n - 1)]))


def ause(
    errors: Sequence[float],
    scores: Sequence[float],
    max_fraction: float = 0.9,
    grid: Sequence[float] | None = None,
) -> float:
    """Area under the sparsification error: ``int_0^max (S_s(f) - S_o(f)) df / S_s(0)``.

    Args:
        errors: ``(n,)`` finite, non-negative errors.
        scores: ``(n,)`` uncertainty scores; the oracle uses ``errors`` as scores.
        max_fraction: upper limit of the integral, in (0, 1) (paper: 0.9).
        grid: ``None`` (default) integrates the step functions exactly; otherwise an increasing
            grid of fractions from 0 to ``max_fraction`` used with the trapezoidal rule.

    Returns:
        AUSE (lower is better; 0 for the oracle ranking). 0 when all errors are 0.
    """
    e = _vec("errors", errors)
    if e.size == 0:
        raise ValueError("errors: empty")
    if (e < 0).any():
        raise ValueError("errors: must be non-negative")
    s = _vec("scores", scores, n=e.size)
    if not (0.0 < max_fraction < 1.0):
        raise ValueError(f"max_fraction: expected a value in (0, 1), got {max_fraction!r}")
    n = e.size
    ms = _kept_means(e, s)
    mo = _kept_means(e, e)
    s0 = ms[0]
    if s0 <= 0:
        return 0.0
    if grid is None:
        area = _step_integral(ms - mo, n, max_fraction)
    else:
        g = _vec("grid", grid)
        if g.size < 2 or g[0] != 0.0 or abs(g[-1] - max_fraction) > 1e-12 or np.any(np.diff(g) <= 0):
            raise ValueError("grid: expected an increasing grid from 0 to max_fraction")
        k = _n_removed(g, n)
        area = float(np.trapezoid(ms[k] - mo[k], g))
    return area / s0


def auc(errors_deg: Sequence[float], tau: float | Sequence[float], method: str = "integer"):
    """Relative-pose AUC@tau in percent.

    Args:
        errors_deg: ``(n,)`` pose errors in degrees; ``+inf`` counts as a failure, NaN is
            rejected (resolve undefined errors upstream).
        tau: threshold(s) in degrees; a scalar gives a float, a sequence an array.
        method: ``"integer"`` (paper): ``100 * mean_{t=1..tau} mean(e <= t)``, ``tau`` a
            positive integer; ``"trapezoid"`` (SuperGlue / LoFTR ``pose_auc``):
            ``100 / tau * integral_0^tau recall(x) dx`` with the piecewise-linear recall curve.
            The two are not interchangeable.
    """
    e = _vec("errors_deg", errors_deg, allow_inf=True)
    if e.size == 0:
        raise ValueError("errors_deg: empty")
    scalar = np.ndim(tau) == 0
    taus = np.atleast_1d(np.asarray(tau, dtype=np.float64))
    if taus.ndim != 1 or not np.all(np.isfinite(taus)) or np.any(taus <= 0):
        raise ValueError(f"tau: expected positive finite threshold(s), got {tau!r}")
    out = np.empty(taus.size)
    if method == "integer":
        if np.any(taus != np.round(taus)):
            raise ValueError(f"tau: method='integer' needs integer thresholds, got {tau!r}")
        es = np.sort(e)
        for k, T in enumerate(taus.astype(np.int64)):
            t = np.arange(1, T + 1, dtype=np.float64)
            out[k] = 100.0 * np.mean(np.searchsorted(es, t, side="right") / e.size)
    elif method == "trapezoid":
        es = np.sort(e)
        recall = np.arange(1, e.size + 1) / e.size
        es = np.concatenate([[0.0], es])
        recall = np.concatenate([[0.0], recall])
        for k, T in enumerate(taus):
            last = int(np.searchsorted(es, T))
            r = np.concatenate([recall[:last], [recall[last - 1]]])
            x = np.concatenate([es[:last], [T]])
            out[k] = 100.0 * np.trapezoid(r, x=x) / T
    else:
        raise ValueError(f"method: expected 'integer' or 'trapezoid', got {method!r}")
    return float(out[0]) if scalar else out


def spearman(x: Sequence[float], y: Sequence[float]) -> float:
    """Spearman rank correlation (Pearson correlation of average ranks); NaN if either is constant."""
    a = _vec("x", x)
    b = _vec("y", y, n=a.size)
    if a.size < 2:
        raise ValueError("x: need at least 2 items")
    ra = rankdata(a) - (a.size + 1) / 2.0
    rb = rankdata(b) - (a.size + 1) / 2.0
    den = np.sqrt(np.sum(ra * ra) * np.sum(rb * rb))
    return float(np.sum(ra * rb) / den) if den > 0 else float("nan")


def auroc(labels: Sequence[int], scores: Sequence[float]) -> float:
    """Area under the ROC curve: ``P(score_pos > score_neg) + 0.5 P(tie)`` (Mann-Whitney U).

    ``labels`` are 1 for positives (e.g. failures). NaN if only one class is present.
    """
    s = _vec("scores", scores)
    y = _labels("labels", labels, s.size)
    n1 = int(y.sum())
    n0 = y.size - n1
    if n1 == 0 or n0 == 0:
        return float("nan")
    r = rankdata(s)
    return float((r[y].sum() - n1 * (n1 + 1) / 2.0) / (n1 * n0))


def ece(probs: Sequence[float], labels: Sequence[int], n_bins: int = 15) -> float:
    """Expected calibration error with ``n_bins`` equal-width bins on [0, 1].

    ``ECE = sum_b (n_b / n) |mean(y in b) - mean(p in b)|``; bin ``b`` holds
    ``p in [b/B, (b+1)/B)``, with ``p = 1`` in the last bin.
    """
    p = _vec("probs", probs)
    if p.size == 0:
        raise ValueError("probs: empty")
    if (p < 0).any() or (p > 1).any():
        raise ValueError("probs: must lie in [0, 1]")
    y = _labels("labels", labels, p.size).astype(np.float64)
    if int(n_bins) != n_bins or n_bins < 1:
        raise ValueError(f"n_bins: expected a positive integer, got {n_bins!r}")
    B = int(n_bins)
    b = np.minimum((p * B).astype(np.int64), B - 1)
    sp = np.bincount(b, weights=p, minlength=B)
    sy = np.bincount(b, weights=y, minlength=B)
    return float(np.sum(np.abs(sy - sp)) / p.size)


def brier(probs: Sequence[float], labels: Sequence[int]) -> float:
    """Brier score ``mean((p - y)^2)``."""
    p = _vec("probs", probs)
    if p.size == 0:
        raise ValueError("probs: empty")
    if (p < 0).any() or (p > 1).any():
        raise ValueError("probs: must lie in [0, 1]")
    y = _labels("labels", labels, p.size)
    return float(np.mean((p - y) ** 2))


class BootstrapCI(NamedTuple):
    """Point estimate and percentile bootstrap interval."""

    estimate: float
    low: float
    high: float


def bootstrap_ci(
    statistic: Callable[..., float],
    *arrays: Sequence[float],
    n_boot: int = 1000,
    confidence: float = 0.95,
    seed: int = 0,
) -> BootstrapCI:
    """Percentile bootstrap confidence interval of ``statistic(*arrays)``.

    Items (the common first axis of ``arrays``) are resampled jointly with replacement,
    ``n_boot`` times, from ``numpy.random.default_rng(seed)`` (deterministic). Replicates
    where the statistic is NaN (e.g. a single-class AUROC) are dropped. Returns the statistic
    on the full data and the ``(1 - confidence) / 2`` and ``(1 + confidence) / 2`` quantiles.
    """
    if not arrays:
        raise ValueError("arrays: need at least one array")
    arrs = [np.asarray(a) for a in arrays]
    n = arrs[0].shape[0] if arrs[0].ndim else 0
    if n < 1 or any(a.ndim == 0 or a.shape[0] != n for a in arrs):
        raise ValueError("arrays: expected non-empty arrays with the same first dimension")
    if int(n_boot) != n_boot or n_boot < 1:
        raise ValueError(f"n_boot: expected a positive integer, got {n_boot!r}")
    if not (0.0 < confidence < 1.0):
        raise ValueError(f"confidence: expected a value in (0, 1), got {confidence!r}")
    est = float(statistic(*arrs))
    rng = np.random.default_rng(seed)
    reps = np.empty(int(n_boot))
    for b in range(int(n_boot)):
        idx = rng.integers(0, n, size=n)
        reps[b] = float(statistic(*(a[idx] for a in arrs)))
    reps = reps[~np.isnan(reps)]
    if reps.size == 0:
        return BootstrapCI(est, float("nan"), float("nan"))
    lo, hi = np.quantile(reps, [(1 - confidence) / 2, (1 + confidence) / 2])
    return BootstrapCI(est, float(lo), float(hi))


def cluster_bootstrap_ci(
    statistics: Mapping[str, Callable[[np.ndarray], float]],
    clusters: Sequence[object],
    n_boot: int = 1000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, BootstrapCI]:
    """Percentile intervals of several statistics under one cluster (block) bootstrap.

    Items are not independent when they come in groups (the pairs of one scene share its
    geometry), so the *clusters* are resampled with replacement and every item of a drawn
    cluster enters the replicate (Davison & Hinkley, *Bootstrap Methods*, 1997, Sec. 3.8;
    Field & Welsh, JASA 2007). All statistics see the same replicates, so the interval of a
    difference of two statistics can be read off a statistic that computes the difference.

    Args:
        statistics: name -> ``f(rows) -> float`` with ``rows`` an ``(m,)`` int64 index array into
            the items (repeated rows are repeated items); ``f(arange(n))`` is the estimate.
        clusters: ``(n,)`` cluster label of each item (any hashable values).
        n_boot: bootstrap replicates, from ``numpy.random.default_rng(seed)`` (deterministic).
        confidence: two-sided coverage of the interval, in (0, 1).

    Returns:
        name -> :class:`BootstrapCI` (estimate on all items, then the quantiles). Replicates
        where a statistic is NaN are dropped for it. With a single cluster every replicate is
        the data itself, so ``low`` and ``high`` are NaN (no between-cluster variation to
        resample).
    """
    labels = np.asarray(clusters)
    if labels.ndim != 1 or labels.size == 0:
        raise ValueError(f"clusters: expected a non-empty (n,) array, got shape {labels.shape}")
    if int(n_boot) != n_boot or n_boot < 1:
        raise ValueError(f"n_boot: expected a positive integer, got {n_boot!r}")
    if not (0.0 < confidence < 1.0):
        raise ValueError(f"confidence: expected a value in (0, 1), got {confidence!r}")
    _, inverse = np.unique(labels, return_inverse=True)
    order = np.argsort(inverse, kind="stable")
    bounds = np.concatenate([[0], np.cumsum(np.bincount(inverse))])
    members = [order[bounds[c]:bounds[c + 1]] for c in range(bounds.size - 1)]
    everything = np.arange(labels.size)
    estimates = {name: float(f(everything)) for name, f in statistics.items()}
    if len(members) < 2:
        return {name: BootstrapCI(est, float("nan"), float("nan")) for name, est in estimates.items()}
    rng = np.random.default_rng(seed)
    reps = {name: np.empty(int(n_boot)) for name in statistics}
    for b in range(int(n_boot)):
        rows = np.concatenate([members[c] for c in rng.integers(0, len(members), size=len(members))])
        for name, f in statistics.items():
            reps[name][b] = float(f(rows))
    out = {}
    q = [(1 - confidence) / 2, (1 + confidence) / 2]
    for name, r in reps.items():
        r = r[~np.isnan(r)]
        lo, hi = np.quantile(r, q) if r.size else (float("nan"), float("nan"))
        out[name] = BootstrapCI(estimates[name], float(lo), float(hi))
    return out
