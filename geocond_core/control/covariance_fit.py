"""Fitting and calibrating edge covariance models on pair tables (:mod:`geocond_core.control.covariance`).

A pair table with the ``psi_gt`` column (``geocond dataset build``) gives, per row, the model inputs and the
error vectors of the feed-forward and bundle-adjusted poses in the convention of
:mod:`geocond_core.control.covariance` (:func:`table_errors`: rotation ``phi`` then direction ``delta``, rad;
``delta`` NaN where the ground truth has no direction), the variances a model publishes for them
(:func:`recommended_variances`, :func:`published_variances`), and from those a model: the MLP trained with the
Gaussian NLL on the training split and early-stopped on the validation split (:func:`fit_covariance_model`),
one calibration factor per block on the validation split's trusted edges (:func:`calibration_scale`: the chi2
curve at its 50 % and 95 % points, the median kept in :data:`CALIBRATION_MEDIAN_RANGE`) and the factors on
bundle adjustment's variances (:func:`fit_ba_scales`). Offline only: the nodes load a fitted model
(:func:`geocond_core.control.covariance.load_covariance_model`) and do not import this module.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from geocond_core.control.covariance import (BA_SOURCES, BLOCKS, UNDEFINED_DIRECTION_PARALLAX_DEG, CovarianceError,
                                             CovarianceModel, error_vectors, model_inputs, nees, valid_ba_rows)

__all__ = ["table_errors", "recommended_variances", "published_variances", "fit_covariance_model", "fit_ba_scales",
           "calibration_scale", "CALIBRATION_MEDIAN_RANGE"]


def table_errors(table: Any, head: Any, policy: Any = None, ba_source: str = "hessian") -> dict[str, Any]:
    """Per-row model inputs and errors of a pair table with the ``psi_gt`` column.

    Returns ``x_ff``/``x_ba (P, 10)`` inputs (``refined`` 0 / 1), ``e_ff``/``e_ba (P, 5)`` errors
    (``phi`` then ``delta``, rad) of the feed-forward and bundle-adjusted poses (``delta`` NaN where the
    ground truth has no direction: ``gt_parallax`` below :data:`UNDEFINED_DIRECTION_PARALLAX_DEG`,
    ``direction_defined (P,)`` False there), ``decision (P,)``, ``trusted (P,)`` (KEEP / REFINE),
    ``refined (P,)`` (BA placed both frames: the table's ``refined`` column, all True for tables without
    it), ``recommended_ba (P,)`` (REFINE and refined: the BA pose is the one recommended, as the predictor
    publishes it), ``u``, ``g``, and ``ba_var (P, 5)``: the table's column of the BA variances
    ``ba_source`` names (:data:`BA_SOURCES`; NaN when it has none), and ``ba_source`` itself.
    """
    from geocond_core.control.decisions import KEEP, REFINE, DecisionPolicy, decide

    if "psi_gt" not in table.columns:
        raise CovarianceError("table has no psi_gt column (ground-truth relative pose): rebuild it with this "
                              "version of geocond dataset build")
    if ba_source not in BA_SOURCES:
        raise CovarianceError(f"ba_source: expected one of {list(BA_SOURCES)}, got {ba_source!r}")
    column = BA_SOURCES[ba_source]
    policy = (policy or DecisionPolicy()).for_model(head)
    out = head.predict(table["phi"], table["psi"])
    u, g = out.uncertainty, out.gate
    p_fail = head.failure_probability(u) if head.calibration else np.full(len(u), np.nan)
    decision = decide(table["phi"], u, g, p_fail, table["lost"], policy)
    phi_ff, d_ff = error_vectors(table["psi"], table["psi_gt"])
    phi_ba, d_ba = error_vectors(table["psi_ba"], table["psi_gt"])
    refined = (np.asarray(table["refined"], bool) if "refined" in table.columns else np.ones(len(u), bool))
    defined = ~(np.nan_to_num(np.asarray(table["gt_parallax"], np.float64), nan=np.inf)
                < UNDEFINED_DIRECTION_PARALLAX_DEG)
    d_ff, d_ba = (np.where(defined[:, None], d, np.nan) for d in (d_ff, d_ba))
    return {"x_ff": model_inputs(table["phi"], u, g, 0.0), "x_ba": model_inputs(table["phi"], u, g, 1.0),
            "e_ff": np.column_stack([phi_ff, d_ff]), "e_ba": np.column_stack([phi_ba, d_ba]),
            "direction_defined": defined,
            "decision": decision, "trusted": (decision == KEEP) | (decision == REFINE), "refined": refined,
            "recommended_ba": (decision == REFINE) & refined, "u": u, "g": g,
            "ba_var": (np.asarray(table[column], np.float64) if column in table.columns
                       else np.full((len(u), 5), np.nan)), "ba_source": ba_source}


def _recommended(te: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    ba = te["recommended_ba"][:, None]
    return np.where(ba, te["x_ba"], te["x_ff"]), np.where(ba, te["e_ba"], te["e_ff"])


def recommended_variances(te: Mapping[str, Any],
                          covariance_model: CovarianceModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What a covariance model publishes for the rows of :func:`table_errors` ``te``: the errors ``(P, 5)``
    of the pose each row recommends (bundle-adjusted for REFINE, else feed-forward), the model's
    calibrated variances ``(P, 5)`` of it (BA's where the model has ``ba_scales``), and ``uses_ba (P,)``,
    where they are BA's. ``te`` must have read the BA variances of the model's ``ba_source``
    (:func:`published_variances` reads them so); :class:`CovarianceError` otherwise."""
    if covariance_model.ba_scales is not None and te.get("ba_source", "hessian") != covariance_model.ba_source:
        raise CovarianceError(f"table errors read the {te.get('ba_source', 'hessian')!r} BA variances, the covariance "
                              f"model scales {covariance_model.ba_source!r} ones: table_errors(..., ba_source="
                              f"{covariance_model.ba_source!r})")
    x, e = _recommended(te)
    return (e, covariance_model.input_variances(x, ba=te["ba_var"]),
            covariance_model.uses_ba(te["ba_var"], x[:, -1]))


def published_variances(table: Any, head: Any, covariance_model: CovarianceModel,
                        policy: Any = None) -> tuple[dict[str, Any], np.ndarray, np.ndarray, np.ndarray]:
    """:func:`table_errors` of ``table`` with the BA variances of the model's ``ba_source``, and
    :func:`recommended_variances` of them: ``(te, errors (P, 5), variances (P, 5), uses_ba (P,))``."""
    te = table_errors(table, head, policy, covariance_model.ba_source)
    return (te, *recommended_variances(te, covariance_model))


def fit_covariance_model(train: Any, val: Any, head: Any, *, hidden: int = 16, seed: int = 0, max_epochs: int = 3000,
                         lr: float = 1e-2, weight_decay: float = 1e-3, patience: int = 300, scale_std: float = 1.0,
                         policy: Any = None, rows: str = "trusted", ba_source: str = "half_sample") -> CovarianceModel:
    """Train on ``train`` (the FF poses of its ``rows``, ``"trusted"`` KEEP / REFINE pairs, the ones a consumer
    fuses, or ``"all"`` non-lost pairs, and their BA poses where BA placed both frames), early-stop and calibrate
    on ``val``; where ``val`` has the column of the BA variances ``ba_source`` names (:data:`BA_SOURCES`), their
    ``ba_scales`` too."""
    import torch

    tr, va = table_errors(train, head, policy, ba_source), table_errors(val, head, policy, ba_source)
    if rows not in ("trusted", "all"):
        raise CovarianceError(f"rows: expected 'trusted' or 'all', got {rows!r}")
    keep_tr = ~np.asarray(train["lost"], bool) & (tr["trusted"] if rows == "trusted" else True)
    keep_va = ~np.asarray(val["lost"], bool) & (va["trusted"] if rows == "trusted" else True)
    ba_tr, ba_va = keep_tr & tr["refined"], keep_va & va["refined"]  # BA poses where BA placed both frames
    X = np.concatenate([tr["x_ff"][keep_tr], tr["x_ba"][ba_tr]])
    E = np.concatenate([tr["e_ff"][keep_tr], tr["e_ba"][ba_tr]])
    Xv = np.concatenate([va["x_ff"][keep_va], va["x_ba"][ba_va]])
    Ev = np.concatenate([va["e_ff"][keep_va], va["e_ba"][ba_va]])
    if len(X) < 20 or len(Xv) < 10:
        raise CovarianceError(f"too few pairs to fit a covariance model (train {len(X)}, val {len(Xv)})")
    mean, std = X.mean(0), X.std(0)
    std = np.where(std > 1e-9, std, 1.0)
    torch.manual_seed(seed)
    # undefined directions (NaN) carry no loss
    Xt, Et, Mt = (torch.tensor(a) for a in ((X - mean) / std, np.nan_to_num(E), np.isfinite(E) * 1.0))
    Xvt, Evt, Mvt = (torch.tensor(a) for a in ((Xv - mean) / std, np.nan_to_num(Ev), np.isfinite(Ev) * 1.0))
    lo, hi = math.log(1e-10), math.log(10.0)
    net = torch.nn.Sequential(torch.nn.Linear(X.shape[1], hidden), torch.nn.Tanh(), torch.nn.Linear(hidden, 5)).double()
    with torch.no_grad():
        net[2].weight.mul_(0.1)
        net[2].bias.copy_(torch.log(((Et.pow(2) * Mt).sum(0) / Mt.sum(0).clamp_min(1.0)).clamp_min(1e-10)))
    opt = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=weight_decay)

    def nll(x: torch.Tensor, e: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
        s = net(x).clamp(lo, hi)
        return 0.5 * ((e.pow(2) * torch.exp(-s) + s) * m).sum(1).mean()

    best, best_state, since = float("inf"), None, 0
    for epoch in range(max_epochs):
        opt.zero_grad()
        loss = nll(Xt, Et, Mt)
        loss.backward()
        opt.step()
        with torch.no_grad():
            v = float(nll(Xvt, Evt, Mvt))
        if v < best - 1e-6:
            best, best_state, since = v, [p.detach().clone() for p in net.parameters()], 0
        else:
            since += 1
            if since > patience:
                break
    with torch.no_grad():
        for p, b in zip(net.parameters(), best_state):
            p.copy_(b)
    W1, b1, W2, b2 = (p.detach().numpy().copy() for p in net.parameters())
    model = CovarianceModel(mean=mean, std=std, W1=W1, b1=b1, W2=W2, b2=b2, scale_std=scale_std,
                            head_model_id=head.model_id)
    # calibration: per block, the median NEES of the validation split's trusted edges -> chi2 median
    xr, er = _recommended(va)
    t = va["trusted"] & keep_va
    if t.sum() < 5:
        raise CovarianceError(f"too few trusted validation pairs to calibrate ({int(t.sum())})")
    raw = np.exp(model.raw_log_variances(xr[t]))
    scales = _block_scales(er[t], raw)
    ba_scales = fit_ba_scales(va, keep_va) if np.isfinite(va["ba_var"]).all(1).any() else None
    data = {"train_pairs": int(keep_tr.sum()), "val_pairs": int(keep_va.sum()), "val_trusted": int(t.sum()),
            "train_scenes": sorted(set(train["scene"].tolist())), "val_scenes": sorted(set(val["scene"].tolist())),
            "epochs": epoch + 1, "val_nll": best, "hidden": hidden, "seed": seed, "rows": rows,
            "table": str(train.meta.get("name", "")), "families": sorted(set(train["family"].tolist()))}
    if ba_scales is not None:
        data["val_ba"] = int(_ba_rows(va, keep_va).sum())
    return CovarianceModel(mean=mean, std=std, W1=W1, b1=b1, W2=W2, b2=b2, scales=scales, scale_std=scale_std,
                           head_model_id=head.model_id, data=data, ba_scales=ba_scales, ba_source=ba_source)


def _ba_rows(te: Mapping[str, np.ndarray], keep: np.ndarray) -> np.ndarray:
    return keep & te["trusted"] & te["recommended_ba"] & valid_ba_rows(te["ba_var"])


def fit_ba_scales(val: Mapping[str, np.ndarray], keep: np.ndarray | None = None) -> dict[str, float]:
    """Per block, the factor on the bundle adjustment variances (``ba_var`` of :func:`table_errors`, the
    source it read) of the trusted, refined rows of ``val`` (and ``keep``), by :func:`calibration_scale`,
    with the same 50 % / 95 % rule as the learned model's (for the Hessian's unit-noise variances: the
    pixel variance they need)."""
    rows = _ba_rows(val, np.ones(len(val["u"]), bool) if keep is None else np.asarray(keep, bool))
    if rows.sum() < 5:
        raise CovarianceError(f"too few refined trusted validation pairs with BA variances ({int(rows.sum())})")
    return _block_scales(val["e_ba"][rows], val["ba_var"][rows])


def _block_scales(errors: np.ndarray, variances: np.ndarray) -> dict[str, float]:
    """:func:`calibration_scale` of each block of errors / raw variances ``(P, 5)`` (rows with NaN errors
    in the block, undefined directions, left out)."""
    out = {}
    for block, cols in BLOCKS.items():
        v = nees(errors[:, list(cols)], variances[:, list(cols)])
        out[block] = calibration_scale(v[np.isfinite(v)], len(cols))
    return out


#: the NEES median interval the calibration keeps (chi2(3) median 2.37 and chi2(2) median 1.39 lie inside)
CALIBRATION_MEDIAN_RANGE = (1.5, 3.5)


def calibration_scale(raw_nees: np.ndarray, dof: int) -> float:
    """Variance scale ``c`` of one block from validation NEES under the raw variances (NEES / c after).

    The scale that fits the chi2(dof) curve at its 50 % and 95 % points in log space (the geometric
    mean of the two single-point scales ``q_p(raw) / chi2.ppf(p)``), limited so the calibrated median
    stays in :data:`CALIBRATION_MEDIAN_RANGE`: heavy-tailed errors (a few failures among trusted edges)
    cannot meet both points with one Gaussian, and this trades a lower median for a wider coverage.
    """
    from scipy.stats import chi2

    v = np.asarray(raw_nees, np.float64)
    med = float(np.median(v))
    c50 = med / chi2.ppf(0.5, dof)
    c95 = float(np.quantile(v, 0.95)) / chi2.ppf(0.95, dof)
    lo, hi = CALIBRATION_MEDIAN_RANGE
    return float(np.clip(math.sqrt(c50 * c95), med / hi, med / lo))
