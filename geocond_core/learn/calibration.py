"""Post-hoc calibration of uncertainty scores (paper Sec. 3.6, Appendix "Calibration").

* :class:`PlattScaler` maps a score ``s`` (e.g. the head's ``u_ij``) to a failure probability
  ``P(e_ij > tau) = sigmoid(a s + b)`` fitted by maximum likelihood on a calibration split
  (Platt 1999).
* :func:`conformal_threshold` picks a score threshold on a calibration split so that the
  failure rate among the kept (low-score) items is at most ``alpha`` with probability at least
  ``1 - delta`` over the draw of the calibration split (distribution-free, finite sample).
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from scipy.special import expit, log_expit
from scipy.stats import beta as beta_dist

__all__ = ["PlattScaler", "conformal_threshold", "clopper_pearson_upper"]


def _scores_labels(scores: object, labels: object, label_name: str) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 1 or s.size == 0:
        raise ValueError(f"scores: expected a non-empty 1-D array, got shape {tuple(s.shape)}")
    if not np.isfinite(s).all():
        raise ValueError("scores: non-finite values")
    y = np.asarray(labels)
    if y.shape != s.shape:
        raise ValueError(f"{label_name}: expected shape {tuple(s.shape)}, got {tuple(y.shape)}")
    if y.dtype != np.bool_ and not np.isin(y, (0, 1)).all():
        raise ValueError(f"{label_name}: expected binary labels (0/1 or bool)")
    return s, y.astype(bool)


class PlattScaler:
    """Platt scaling ``p(s) = sigmoid(a s + b)``.

    ``fit`` minimises the negative log-likelihood ``-sum_i [y_i log p_i + (1 - y_i) log(1 - p_i)]``
    (+ ``l2 (a'^2 + b'^2) / 2`` on the standardised parameters, default 1e-6, which only keeps
    the problem well posed on separable data) by Newton's method with step halving, on
    standardised scores for conditioning. With ``prior_correction=True`` the targets are Platt's
    smoothed labels ``(N+ + 1) / (N+ + 2)`` and ``1 / (N- + 2)``.

    Attributes after ``fit``: ``a``, ``b`` (for raw scores), ``n_iter``, ``converged``.
    """

    def __init__(self, l2: float = 1e-6, prior_correction: bool = False, max_iter: int = 100, tol: float = 1e-10):
        if not (np.isfinite(l2) and l2 >= 0):
            raise ValueError(f"l2: expected a non-negative number, got {l2!r}")
        self.l2 = float(l2)
        self.prior_correction = bool(prior_correction)
        self.max_iter = int(max_iter)
        self.tol = float(tol)
        self.a: float | None = None
        self.b: float | None = None
        self.n_iter = 0
        self.converged = False

    def fit(self, scores: Sequence[float], labels: Sequence[int]) -> "PlattScaler":
        """Fit on calibration ``scores (n,)`` and binary ``labels (n,)`` (1 = failure)."""
        s, y = _scores_labels(scores, labels, "labels")
        mu = float(s.mean())
        sd = float(s.std())
        sd = sd if sd > 0 else 1.0
        z = (s - mu) / sd
        if self.prior_correction:
            n1 = int(y.sum())
            n0 = y.size - n1
            tgt = np.where(y, (n1 + 1.0) / (n1 + 2.0), 1.0 / (n0 + 2.0))
        else:
            tgt = y.astype(np.float64)
        X = np.stack([z, np.ones_like(z)], axis=1)
        lam = self.l2

        def nll(th: np.ndarray) -> float:
            f = X @ th
            return float(-np.sum(tgt * log_expit(f) + (1 - tgt) * log_expit(-f)) + 0.5 * lam * th @ th)

        th = np.zeros(2)
        cur = nll(th)
        self.converged = False
        for it in range(1, self.max_iter + 1):
            p = expit(X @ th)
            g = X.T @ (p - tgt) + lam * th
            Hm = (X * (p * (1 - p))[:, None]).T @ X + lam * np.eye(2)
            try:
                step = np.linalg.solve(Hm, g)
            except np.linalg.LinAlgError:
                step = g / max(np.abs(np.diag(Hm)).max(), 1e-12)
            t = 1.0
            while True:
                new = th - t * step
                val = nll(new)
                if val <= cur + 1e-12 or t < 1e-10:
                    break
                t *= 0.5
            th, prev = new, cur
            cur = val
            self.n_iter = it
            if np.abs(t * step).max() < self.tol or abs(prev - cur) < self.tol * max(1.0, abs(cur)):
                self.converged = True
                break
        a_z, b_z = th
        self.a = float(a_z / sd)
        self.b = float(b_z - a_z * mu / sd)
        return self

    def _check(self) -> None:
        if self.a is None or self.b is None:
            raise RuntimeError("PlattScaler: call fit() first")

    def decision_function(self, scores: Sequence[float]) -> np.ndarray:
        """Logits ``a s + b`` of ``scores (*)``."""
        self._check()
        s = np.asarray(scores, dtype=np.float64)
        return self.a * s + self.b  # type: ignore[operator]

    def predict_proba(self, scores: Sequence[float]) -> np.ndarray:
        """Calibrated probabilities ``sigmoid(a s + b)`` of ``scores (*)`` (float64, in [0, 1])."""
        return expit(self.decision_function(scores))

    def to_dict(self) -> dict[str, Any]:
        """Parameters as a JSON-serialisable dict (``{"a", "b"}``)."""
        self._check()
        return {"type": "platt", "a": self.a, "b": self.b}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "PlattScaler":
        """Inverse of :meth:`to_dict`."""
        if d.get("type", "platt") != "platt" or "a" not in d or "b" not in d:
            raise ValueError(f"PlattScaler.from_dict: expected keys 'a', 'b', got {sorted(d)}")
        obj = cls()
        obj.a, obj.b = float(d["a"]), float(d["b"])
        if not (np.isfinite(obj.a) and np.isfinite(obj.b)):
            raise ValueError("PlattScaler.from_dict: non-finite parameters")
        return obj

    def __repr__(self) -> str:
        return f"PlattScaler(a={self.a}, b={self.b})"


def clopper_pearson_upper(k: np.ndarray | int, n: np.ndarray | int, delta: float) -> np.ndarray:
    """One-sided ``1 - delta`` Clopper-Pearson upper bound on a binomial rate (``k`` of ``n``).

    ``U = Beta^{-1}(1 - delta; k + 1, n - k)`` for ``k < n``, and 1 for ``k = n`` (Clopper &
    Pearson 1934).
    """
    k = np.asarray(k, dtype=np.float64)
    n = np.asarray(n, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        u = beta_dist.ppf(1.0 - delta, k + 1.0, np.maximum(n - k, 1e-300))
    return np.where(k < n, u, 1.0)


def conformal_threshold(
    scores: Sequence[float], failures: Sequence[int], alpha: float, delta: float = 0.05
) -> float:
    """Split-conformal (risk-controlling) score threshold at failure risk ``alpha``.

    Keep an item iff ``score <= threshold``. On the calibration split sort the scores
    ``s_(1) <= ... <= s_(n)`` and let ``F_k`` be the number of failures among the ``k`` lowest.
    The finite-sample-corrected failure rate of the set of size ``k`` is the Clopper-Pearson
    upper bound

        ``U_k = Beta^{-1}(1 - delta; F_k + 1, k - F_k)``  (``U_k = 1`` if ``F_k = k``).

    Candidate sizes ``k`` are those where the threshold ``s_(k)`` separates distinct scores
    (``s_(k) < s_(k+1)`` or ``k = n``). Hypotheses ``H_k: risk(s_(k)) > alpha`` are tested in the
    fixed sequence of increasing ``k``, starting at the smallest ``k`` with ``1 - delta^(1/k) <=
    alpha`` (smaller sets cannot pass even with no failure), and rejected while
    ``U_k <= alpha``. The threshold is ``s_(k_hat)`` for the last rejected ``k_hat``: the largest
    low-score set reached whose corrected failure rate is ``<= alpha``; ``-inf`` (keep
    nothing) if the first test fails.

    Guarantee (fixed-sequence testing, Learn-then-Test: Angelopoulos et al. 2021; Bates et al.
    2021): for exchangeable calibration and test items, ``P(failure rate among kept test items
    > alpha) <= delta`` over the calibration draw. (Taking the largest ``k`` with ``U_k <= alpha``
    over *all* sizes, or the plain ``(F_k + 1) / (k + 1)`` correction, does not have it.)

    Args:
        scores: ``(n,)`` finite calibration scores (higher = less reliable).
        failures: ``(n,)`` binary failure labels (1 = failure, e.g. ``e_ij > tau``).
        alpha: target failure rate in (0, 1).
        delta: allowed probability of exceeding ``alpha``, in (0, 1).
    """
    s, f = _scores_labels(scores, failures, "failures")
    if not (0.0 < alpha < 1.0):
        raise ValueError(f"alpha: expected a value in (0, 1), got {alpha!r}")
    if not (0.0 < delta < 1.0):
        raise ValueError(f"delta: expected a value in (0, 1), got {delta!r}")
    order = np.argsort(s, kind="stable")
    ss = s[order]
    F = np.cumsum(f[order])
    n = ss.size
    k = np.arange(1, n + 1)
    boundary = np.append(ss[:-1] < ss[1:], True)
    k_min = int(np.ceil(np.log(delta) / np.log1p(-alpha) - 1e-12))
    cand = k[boundary & (k >= k_min)]
    if cand.size == 0:
        return float("-inf")
    U = clopper_pearson_upper(F[cand - 1], cand, delta)
    fail = np.flatnonzero(U > alpha)
    last = cand.size - 1 if fail.size == 0 else int(fail[0]) - 1
    if last < 0:
        return float("-inf")
    return float(ss[cand[last] - 1])
