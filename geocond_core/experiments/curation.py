"""Calibrated failure probabilities and conformal pseudo-label curation (paper Sec. 4.5, supp. B).

Two reliability scores are turned into a catastrophic-failure probability ``P(e_ij > tau)``
(``tau`` = 30 deg by default; ``e = max(d_R, d_t)`` the feed-forward pose error, degrees) by
Platt scaling (Platt 1999) fitted on a *calibration split* of the in-domain table (its ``val``
split, the one ``geocond train`` uses):

* ``geocond``: the head's ``u``; the checkpoint's stored calibration ``{"a", "b", "tau_deg"}``
  is used when its ``tau_deg`` matches, otherwise it is refitted on the calibration split;
* ``native``: the backbone's native-confidence score (``table["native"]``, higher = less
  confident), Platt-scaled on the same split;
* ``backbone_flag``: the backbone's own signals as a probability: a pair with a frame it flagged
  lost gets the failure rate of the flagged pairs of the same split (Laplace-smoothed), any other
  pair the native score Platt-scaled on the unflagged pairs of that split. Without any flag it is
  ``native``.

Both tables also report every score on the pairs the backbone did not flag (``unflagged``): what
GeoCond adds where the backbone announces nothing.

:func:`calibration_table` reports ECE (15 equal-width bins), Brier score and AUROC of both
probabilities on each evaluation table (in domain and OOD; paper supp. Table "calibration").

:func:`conformal_curation` keeps a pose pseudo-label iff its score is at most a split-conformal
threshold (:func:`geocond_core.learn.calibration.conformal_threshold`, Learn-then-Test with a
Clopper-Pearson bound: the catastrophic rate among kept labels exceeds ``alpha`` with
probability at most ``delta`` over the calibration draw; Angelopoulos et al. 2021, Bates et al.
2021). Split-conformal control needs calibration and test labels to be exchangeable, so the
evaluation table's *scenes* are split at random into a conformal-calibration part and a
held-out part (``n_trials`` seeded splits); the threshold is fitted on the first and
``yield`` (fraction of held-out pairs kept) and ``risk`` (catastrophic rate among the kept
held-out pairs; 0 when none is kept) are measured on the second. The ``oracle`` keeps by the
true error. Scores are compared at the same ``alpha`` and ``delta``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from geocond_core.learn.calibration import PlattScaler, conformal_threshold
from geocond_core.learn.head import GeoCondModel
from geocond_core.metrics import auroc, bootstrap_ci, brier, ece
from geocond_core.pairtable import PairTable
from geocond_core.learn.teachers import failure_labels

__all__ = ["ALPHAS", "SCORES", "DEFAULT_TAU_DEG", "ECE_BINS", "FailureCalibration", "fit_failure_calibration", "calibration_metrics", "calibration_table", "conformal_curation", "curation_experiment"]

DEFAULT_TAU_DEG = 30.0
ALPHAS = (0.05, 0.1, 0.2)
#: the scores both experiments compare (``backbone_flag``: the backbone's own signals)
SCORES = ("native", "backbone_flag", "geocond")
ECE_BINS = 15


# --------------------------------------------------------------------------- calibration
@dataclass(frozen=True)
class FailureCalibration:
    """Platt scalers mapping ``u`` and the native score to ``P(e > tau_deg)``, and the backbone's flag.

    ``source`` says where each came from (``"checkpoint"`` or ``"<split> split, n=..."``);
    ``unflagged_native`` / ``flagged_rate``: the ``backbone_flag`` probability (module docstring;
    None / NaN when the calibration split has no flagged pair).
    """

    tau_deg: float
    geocond: PlattScaler
    native: PlattScaler
    source: Mapping[str, str]
    unflagged_native: PlattScaler | None = None
    flagged_rate: float = float("nan")

    def probabilities(self, u: np.ndarray, native: np.ndarray, lost: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """``{"geocond", "native", "fusion"}`` failure probabilities ``(P,)``; ``fusion`` is their mean;
        with ``lost (P,)`` bool (a frame of the pair flagged lost) also ``"backbone_flag"``."""
        pg = self.geocond.predict_proba(np.asarray(u, np.float64))
        pn = self.native.predict_proba(np.asarray(native, np.float64))
        out = {"geocond": pg, "native": pn, "fusion": 0.5 * (pg + pn)}
        if lost is not None:
            if self.unflagged_native is None:
                out["backbone_flag"] = pn
            else:
                p = self.unflagged_native.predict_proba(np.asarray(native, np.float64))
                out["backbone_flag"] = np.where(np.asarray(lost, bool), self.flagged_rate, p)
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"tau_deg": self.tau_deg, "geocond": self.geocond.to_dict(), "native": self.native.to_dict(),
                "unflagged_native": self.unflagged_native.to_dict() if self.unflagged_native else None,
                "flagged_rate": self.flagged_rate, "source": dict(self.source)}


def _fit(scores: np.ndarray, fail: np.ndarray, what: str) -> PlattScaler:
    ok = np.isfinite(scores)
    if ok.sum() < 2 or fail[ok].all() or not fail[ok].any():
        raise ValueError(f"{what}: the calibration split needs both failures and successes "
                         f"({int(fail[ok].sum())} of {int(ok.sum())} are failures)")
    return PlattScaler().fit(scores[ok], fail[ok])


def fit_failure_calibration(model: GeoCondModel, cal_table: PairTable, tau_deg: float | None = None,
                            split: str = "val") -> FailureCalibration:
    """Platt scalers for ``u`` and ``native`` at ``tau_deg`` (default: the checkpoint's, else 30).

    The native scaler is always fitted on ``cal_table.split(split)``; the GeoCond one comes from
    the checkpoint when it is calibrated at the same ``tau``, else it is fitted on that split.
    """
    ckpt = dict(model.calibration) if model.calibration else None
    tau = float(tau_deg if tau_deg is not None else (ckpt or {}).get("tau_deg", DEFAULT_TAU_DEG))
    if not (np.isfinite(tau) and 0 < tau <= 180):
        raise ValueError(f"tau_deg: expected a value in (0, 180], got {tau}")
    cal = cal_table.split(split)
    if len(cal) == 0:
        raise ValueError(f"cal_table: its {split!r} split is empty")
    fail = failure_labels(cal["err_ff"], tau)
    source = {"native": f"{split} split of {cal_table.meta.get('name', 'table')}, n={len(cal)}"}
    native = _fit(cal["native"].astype(np.float64), fail, "native")
    lost = np.asarray(cal["lost"], bool)
    unflagged, rate = None, float("nan")
    if lost.any():  # without a flag the backbone's own signal is its native score
        try:
            unflagged = _fit(cal["native"][~lost].astype(np.float64), fail[~lost], "native (unflagged pairs)")
        except ValueError:  # unflagged pairs all succeed (or all fail): their probability is the native one
            unflagged = native
        rate = float((fail[lost].sum() + 1.0) / (lost.sum() + 2.0))
        source["backbone_flag"] = f"{source['native']}, {int(lost.sum())} flagged"
    if ckpt and abs(float(ckpt.get("tau_deg", np.nan)) - tau) < 1e-9:
        geocond = PlattScaler.from_dict({"a": ckpt["a"], "b": ckpt["b"]})
        source["geocond"] = f"checkpoint ({ckpt.get('split', '?')} split, n={ckpt.get('n', '?')})"
    else:
        u = model.predict(cal["phi"], cal["psi"]).uncertainty
        geocond = _fit(u, fail, "geocond")
        source["geocond"] = source["native"]
    return FailureCalibration(tau, geocond, native, source, unflagged, rate)


def calibration_metrics(probs: np.ndarray, failures: np.ndarray, n_bins: int = ECE_BINS,
                        n_boot: int = 0, seed: int = 0) -> dict[str, float]:
    """ECE, Brier, AUROC of failure probabilities ``(P,)`` against binary ``failures`` ``(P,)``.

    With ``n_boot > 0`` also a percentile bootstrap 95% CI of the AUROC (``auroc_low/high``).
    """
    p = np.asarray(probs, np.float64)
    y = np.asarray(failures, bool)
    out = {"n": int(p.size), "failure_rate": float(y.mean()), "mean_prob": float(p.mean()),
           "ece": ece(p, y, n_bins), "brier": brier(p, y), "auroc": auroc(y, p)}
    if n_boot > 0:
        ci = bootstrap_ci(lambda a, b: auroc(a, b), y, p, n_boot=n_boot, seed=seed)
        out["auroc_low"], out["auroc_high"] = ci.low, ci.high
    return out


def calibration_table(model: GeoCondModel, cal_table: PairTable, eval_tables: Mapping[str, PairTable], *,
                      tau_deg: float | None = None, n_bins: int = ECE_BINS, n_boot: int = 200,
                      calibration: FailureCalibration | None = None) -> dict[str, Any]:
    """Paper calibration table: ``{"tau_deg", "calibration", "rows": {eval: {score: metrics}}}``.

    ``eval_tables`` maps a name (e.g. ``"in-domain"``, ``"OOD"``) to the rows to evaluate; the
    calibration split of ``cal_table`` must not be among them (it is the fitting data).
    """
    cal = calibration or fit_failure_calibration(model, cal_table, tau_deg)
    rows: dict[str, Any] = {}
    curves: dict[str, Any] = {}
    for name, t in eval_tables.items():
        if len(t) == 0:
            raise ValueError(f"eval table {name!r} has no rows")
        u = model.predict(t["phi"], t["psi"]).uncertainty
        lost = np.asarray(t["lost"], bool)
        probs = cal.probabilities(u, t["native"], lost)
        fail = failure_labels(t["err_ff"], cal.tau_deg)
        rows[name] = {s: calibration_metrics(probs[s], fail, n_bins, n_boot) for s in SCORES}
        rows[name]["n_scenes"] = len(t.scenes)
        rows[name]["families"] = sorted(set(t["family"].tolist()))
        rows[name]["n_flagged"] = int(lost.sum())
        if lost.any() and (~lost).sum() >= 2 and 0 < fail[~lost].sum() < (~lost).sum():
            rows[name]["unflagged"] = {s: calibration_metrics(probs[s][~lost], fail[~lost], n_bins, n_boot)
                                       for s in ("native", "geocond")}
        curves[name] = {s: _reliability(probs[s], fail, n_bins) for s in SCORES}
    return {"tau_deg": cal.tau_deg, "calibration": cal.to_dict(), "n_bins": n_bins, "rows": rows,
            "_curves": curves}


def _reliability(p: np.ndarray, y: np.ndarray, n_bins: int) -> dict[str, list[float]]:
    b = np.minimum((p * n_bins).astype(np.int64), n_bins - 1)
    n = np.bincount(b, minlength=n_bins)
    with np.errstate(invalid="ignore"):
        conf = np.bincount(b, weights=p, minlength=n_bins) / n
        acc = np.bincount(b, weights=y.astype(float), minlength=n_bins) / n
    keep = n > 0
    return {"conf": conf[keep].tolist(), "freq": acc[keep].tolist(), "n": n[keep].tolist()}


# --------------------------------------------------------------------------- conformal curation
def _scene_split(groups: np.ndarray, cal_fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Boolean mask ``(P,)``: rows whose group was drawn into the calibration part."""
    uniq = np.unique(groups)
    n_cal = int(round(cal_fraction * uniq.size))
    n_cal = min(max(n_cal, 1), uniq.size - 1)
    cal_groups = rng.choice(uniq, size=n_cal, replace=False)
    return np.isin(groups, cal_groups)


def conformal_curation(scores: Mapping[str, np.ndarray], errors: np.ndarray, groups: np.ndarray, *,
                       alphas: Sequence[float] = ALPHAS, tau_deg: float = DEFAULT_TAU_DEG, n_trials: int = 20,
                       cal_fraction: float = 0.5, delta: float = 0.05, seed: int = 0) -> dict[str, Any]:
    """Yield and realised risk of split-conformal curation for each score (see module docstring).

    Args:
        scores: name -> ``(P,)`` finite scores, higher = less reliable (e.g. calibrated failure
            probabilities; ``"oracle"`` is added as the error itself unless given).
        errors: ``(P,)`` pose errors in degrees (NaN counts as a failure).
        groups: ``(P,)`` exchangeable units (scene ids): calibration and held-out parts never
            share a group.
        alphas: target catastrophic-label rates in (0, 1).
        tau_deg: failure threshold ``e > tau``.
        n_trials: random calibration / held-out splits (seeded, the same for every score).
        cal_fraction: fraction of the groups used for calibration.
        delta: failure probability of the risk guarantee (:func:`conformal_threshold`).

    Returns:
        ``{"alphas", "n_trials", ..., "scores": {name: {str(alpha): {"yield", "yield_std",
        "risk", "risk_max", "exceed_rate"}}}}``; ``exceed_rate`` is the fraction of trials whose
        held-out risk exceeds ``alpha``.
    """
    e = np.asarray(errors, np.float64)
    if e.ndim != 1 or e.size == 0:
        raise ValueError(f"errors: expected a non-empty (P,) array, got shape {e.shape}")
    g = np.asarray(groups)
    if g.shape != e.shape:
        raise ValueError(f"groups: expected shape {e.shape}, got {g.shape}")
    if np.unique(g).size < 2:
        raise ValueError("groups: need at least 2 groups (scenes) to split")
    S = {k: np.asarray(v, np.float64) for k, v in scores.items()}
    S.setdefault("oracle", np.where(np.isfinite(e), e, 180.0))
    for k, v in S.items():
        if v.shape != e.shape:
            raise ValueError(f"scores[{k!r}]: expected shape {e.shape}, got {v.shape}")
        if not np.isfinite(v).all():
            raise ValueError(f"scores[{k!r}]: non-finite values")
    for a in alphas:
        if not 0 < a < 1:
            raise ValueError(f"alphas: expected values in (0, 1), got {a}")
    if not 0 < cal_fraction < 1:
        raise ValueError(f"cal_fraction: expected a value in (0, 1), got {cal_fraction}")
    if int(n_trials) < 1:
        raise ValueError(f"n_trials: expected >= 1, got {n_trials}")
    fail = failure_labels(e, tau_deg)
    rng = np.random.default_rng(seed)
    raw = {k: {a: ([], []) for a in alphas} for k in S}
    n_cal, n_test = [], []
    for _ in range(int(n_trials)):
        cal = _scene_split(g, cal_fraction, rng)
        test = ~cal
        n_cal.append(int(cal.sum()))
        n_test.append(int(test.sum()))
        for k, s in S.items():
            for a in alphas:
                thr = conformal_threshold(s[cal], fail[cal], a, delta)
                kept = s[test] <= thr
                y = float(kept.mean())
                r = float(fail[test][kept].mean()) if kept.any() else 0.0
                raw[k][a][0].append(y)
                raw[k][a][1].append(r)
    out: dict[str, Any] = {"alphas": list(alphas), "n_trials": int(n_trials), "delta": delta, "tau_deg": tau_deg,
                           "cal_fraction": cal_fraction, "n_pairs": int(e.size), "n_groups": int(np.unique(g).size),
                           "failure_rate": float(fail.mean()), "n_cal_mean": float(np.mean(n_cal)),
                           "n_test_mean": float(np.mean(n_test)), "scores": {}}
    for k in S:
        out["scores"][k] = {}
        for a in alphas:
            y, r = np.array(raw[k][a][0]), np.array(raw[k][a][1])
            out["scores"][k][str(a)] = {"yield": float(y.mean()), "yield_std": float(y.std()),
                                        "risk": float(r.mean()), "risk_max": float(r.max()),
                                        "exceed_rate": float(np.mean(r > a))}
    return out


def curation_experiment(model: GeoCondModel, cal_table: PairTable, eval_table: PairTable, *,
                        alphas: Sequence[float] = ALPHAS, tau_deg: float | None = None, n_trials: int = 20,
                        cal_fraction: float = 0.5, delta: float = 0.05, seed: int = 0,
                        calibration: FailureCalibration | None = None) -> dict[str, Any]:
    """Conformal curation of ``eval_table``'s pairs with native, backbone-flag, GeoCond and oracle scores
    (``"unflagged"``: native, GeoCond and oracle on the pairs the backbone did not flag).

    Failure probabilities come from :func:`fit_failure_calibration` on ``cal_table``; the
    conformal thresholds from random scene halves of ``eval_table`` (:func:`conformal_curation`).
    """
    cal = calibration or fit_failure_calibration(model, cal_table, tau_deg)
    if len(eval_table) == 0:
        raise ValueError("eval_table has no rows")
    u = model.predict(eval_table["phi"], eval_table["psi"]).uncertainty
    lost = np.asarray(eval_table["lost"], bool)
    probs = cal.probabilities(u, eval_table["native"], lost)
    kw = dict(alphas=alphas, tau_deg=cal.tau_deg, n_trials=n_trials, cal_fraction=cal_fraction, delta=delta, seed=seed)
    res = conformal_curation({s: probs[s] for s in SCORES}, eval_table["err_ff"], eval_table["scene"], **kw)
    res["n_flagged"] = int(lost.sum())
    if lost.any() and np.unique(eval_table["scene"][~lost]).size >= 2:
        res["unflagged"] = conformal_curation({s: probs[s][~lost] for s in ("native", "geocond")},
                                              eval_table["err_ff"][~lost], eval_table["scene"][~lost], **kw)
    res["calibration"] = cal.to_dict()
    res["families"] = sorted(set(eval_table["family"].tolist()))
    res["model_id"] = model.model_id
    return res


# --------------------------------------------------------------------------- reports


