"""Consistency of edge covariances against ground truth: NEES, chi2 ellipsoid coverage, gating (issue 18).

Report and evaluation code (the predictor does not run it): the errors and variances follow the
convention of :mod:`geocond_core.control.covariance` (rotation ``phi`` 3 dof about camera-i axes,
translation direction ``delta`` 2 dof tangent to the unit sphere; rad, rad^2). A consistent
covariance gives NEES ~ chi2(dof): median 2.37 / 1.39, and a fraction ``p`` of the edges inside
the ``p`` ellipsoid (Bar-Shalom, Li & Kirubarajan, *Estimation with Applications to Tracking and
Navigation*, 2001, sec. 5.4).
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from geocond_core.control.covariance import (BLOCKS, CHI2_MEDIAN, UNDEFINED_DIRECTION_TRANSLATION, CovarianceError,
                                             coverage, error_vectors, nees, tangent_basis)
from geocond_core.control.covariance_fit import published_variances
from geocond_core.learn.head import GeoCondModel
from geocond_core.pairtable import PairTable

__all__ = ["LEVELS", "GATE_FAILURE_DEG", "COVARIANCE_TARGETS", "consistency", "covariance_nees",
           "consistency_from_nees", "covariance_consistency"]

#: the nominal probabilities of the coverage curves
LEVELS: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99)


#: gross error per block [deg] for the gating figures of :func:`consistency`
GATE_FAILURE_DEG: Mapping[str, float] = {"rotation": 2.0, "direction": 10.0}

#: the issue's consistency targets: NEES median interval and 95 % coverage interval per block
COVARIANCE_TARGETS = {"nees_median": (1.5, 3.5), "coverage95": (0.90, 0.98)}


def consistency(errors: np.ndarray, variances: np.ndarray, levels: Sequence[float] = LEVELS,
                failure_probability: np.ndarray | None = None) -> dict[str, Any]:
    """NEES median and ellipsoid coverage per block of errors / variances ``(P, 5)`` (rad, rad^2), and
    Mahalanobis gating at the 95 % ellipsoid: ``gate_rejected`` the fraction of the edges off by more
    than :data:`GATE_FAILURE_DEG` that fall outside it (NaN without any), ``gate_accepted`` that of
    the others inside it. With ``failure_probability (P,)`` (the predictor's, of the same edges),
    ``p_fail_gross`` / ``p_fail_others``: its median over the gross edges and over the others."""
    from scipy.stats import chi2

    out: dict[str, Any] = {"n": int(len(errors))}
    pf_all = None
    if failure_probability is not None:
        pf_all = np.asarray(failure_probability, np.float64).reshape(-1)
        if pf_all.shape != (len(errors),):
            raise CovarianceError(f"failure_probability: expected ({len(errors)},), got {pf_all.shape}")
    for block, cols in BLOCKS.items():
        c = list(cols)
        ok = np.isfinite(errors[:, c]).all(1)  # NaN: an undefined direction (coinciding ground-truth centres)
        v = nees(errors[ok][:, c], variances[ok][:, c]) if ok.any() else np.zeros(0)
        cov = coverage(v, len(c), levels)
        ang = np.degrees(np.linalg.norm(errors[ok][:, c], axis=1)) if ok.any() else np.zeros(0)
        out[block] = {"dof": len(c), "n": int(ok.sum()), "nees_median": float(np.median(v)) if len(v) else float("nan"),
                      "chi2_median": CHI2_MEDIAN[block],
                      "error_deg_p50": float(np.median(ang)) if len(ang) else float("nan"),
                      "error_deg_p95": float(np.quantile(ang, 0.95)) if len(ang) else float("nan"),
                      "coverage95": float(cov[list(levels).index(0.95)]) if 0.95 in levels else float("nan"),
                      "curve": {"levels": list(levels), "coverage": cov.tolist()}}
        inside, bad = v <= chi2.ppf(0.95, len(c)), ang > GATE_FAILURE_DEG[block]
        out[block] |= {"gate_failure_deg": GATE_FAILURE_DEG[block], "n_gross": int(bad.sum()),
                       "gate_rejected": float(np.mean(~inside[bad])) if bad.any() else float("nan"),
                       "gate_accepted": float(np.mean(inside[~bad])) if (~bad).any() else float("nan")}
        if pf_all is not None:
            pf = pf_all[ok]
            out[block] |= {"p_fail_gross": float(np.median(pf[bad])) if bad.any() else float("nan"),
                           "p_fail_others": float(np.median(pf[~bad])) if (~bad).any() else float("nan")}
    return out


def covariance_nees(T_est: np.ndarray, T_true: np.ndarray, cov: np.ndarray) -> dict[str, np.ndarray]:
    """Rotation (3 dof) and direction (2 dof) NEES ``(P,)`` of any ROS-order covariances ``cov (P, 6, 6)``
    (or ``(P, 36)``) of ``T_est (P,4,4)`` against ``T_true`` (translation direction only).

    The direction block is the translation block seen in the tangent basis at ``t_est``:
    ``Sigma_dir = U^T Sigma_rho U / |t|^2`` with ``U = R_est^T B`` (``rho = |t| R^T B delta``).
    Used for published messages (e.g. the u-derived fallback) as for the learned model. The direction
    NEES is NaN where ``T_true``'s translation is shorter than :data:`UNDEFINED_DIRECTION_TRANSLATION`
    (coinciding centres: no direction).
    """
    C = np.asarray(cov, np.float64).reshape(-1, 6, 6)
    T_est = np.asarray(T_est, np.float64)
    phi, delta = error_vectors(T_est, T_true)
    rot = np.einsum("pa,pab,pb->p", phi, np.linalg.inv(C[:, 3:, 3:]), phi)
    t = T_est[:, :3, 3]
    n = np.linalg.norm(t, axis=1)
    B = tangent_basis(t)
    U = np.swapaxes(T_est[:, :3, :3], 1, 2) @ B
    S = np.swapaxes(U, 1, 2) @ C[:, :3, :3] @ U / np.maximum(n, 1e-300)[:, None, None] ** 2
    dirn = np.einsum("pa,pab,pb->p", delta, np.linalg.inv(S), delta)
    dirn[np.linalg.norm(np.asarray(T_true, np.float64)[:, :3, 3], axis=1) < UNDEFINED_DIRECTION_TRANSLATION] = np.nan
    return {"rotation": rot, "direction": dirn}


def consistency_from_nees(values: Mapping[str, np.ndarray], levels: Sequence[float] = LEVELS) -> dict[str, Any]:
    """:func:`consistency`'s layout from per-block NEES arrays."""
    out: dict[str, Any] = {"n": int(len(next(iter(values.values()))))}
    for block, v in values.items():
        dof = len(BLOCKS[block])
        v = np.asarray(v, np.float64)
        v = v[np.isfinite(v)]  # NaN: an undefined direction
        cov = coverage(v, dof, levels)
        out[block] = {"dof": dof, "n": int(len(v)), "nees_median": float(np.median(v)) if len(v) else float("nan"),
                      "chi2_median": CHI2_MEDIAN[block], "coverage95": float(cov[list(levels).index(0.95)]),
                      "curve": {"levels": list(levels), "coverage": cov.tolist()}}
    return out


def covariance_consistency(table: PairTable, model: GeoCondModel, covariance_model: Any,
                           policy: Any = None) -> dict[str, Any]:
    """NEES and ellipsoid coverage of the calibrated edge covariances, per split and family.

    Trusted edges (KEEP / REFINE under ``policy``, default :class:`~geocond_core.control.decisions.DecisionPolicy`)
    of every split present in ``table`` (which needs the ``psi_gt`` column); the error is that of the
    recommended pose (bundle-adjusted for REFINE, else feed-forward), rotation 3 dof and translation
    direction 2 dof (:mod:`geocond_core.control.covariance`; pairs whose ground-truth centres coincide have no
    direction and are left out of that block, its ``n``). Returns ``{split: {"all": block metrics,
    family: ...}}`` with :func:`consistency` blocks (``nees_median``,
    ``coverage95``, coverage curve) and the per-edge NEES of ``"all"`` under ``"_nees"`` for plots.
    """
    out: dict[str, Any] = {}
    for split in [s for s in ("train", "val", "test") if (table["split"] == s).any()]:
        t = table.split(split)
        te, e, var, use_ba = published_variances(t, model, covariance_model, policy)
        keep = te["trusted"]
        pf = model.failure_probability(te["u"]) if model.calibration else None
        res = {"all": consistency(e[keep], var[keep], failure_probability=None if pf is None else pf[keep])
               | {"n_pairs": int(len(t)), "n_scenes": len(t.scenes), "n_ba": int((keep & use_ba).sum())}}
        for fam in sorted(set(t["family"].tolist())):
            m = keep & (t["family"] == fam)
            res[fam] = consistency(e[m], var[m], failure_probability=None if pf is None else pf[m])
        res["_nees"] = {b: v[np.isfinite(v)] for b, c in BLOCKS.items()
                        for v in [nees(e[keep][:, list(c)], var[keep][:, list(c)])]}
        out[split] = res
    return out
