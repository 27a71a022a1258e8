"""The offline evaluator: from a pair table to the paper's tables, as Markdown + JSON + PNG.

Everything is computed on the pairs of one evaluation table (``P`` rows) against the
feed-forward pose error ``err_ff`` (degrees):

* uncertainty ranking: AUSE (lower is better) and Spearman (vs error) of every score
  (paper Tables 3 and 4): ``geocond`` (the head's ``u``), ``backbone_flag`` (the backbone's own
  lost flag, then native confidence: :func:`geocond_core.evaluation.run_summary.backbone_flag_score`), and
  the same ranking of :data:`UNFLAGGED_SCORES` on the pairs the backbone did not flag
  (``unflagged``); the baselines of
  :mod:`geocond_core.learn.baselines` (native, parallax, inlier, orbit, cycle, and when a training
  table is given: nll, ensemble, mcdropout, and the gt_head / orbit_head GeoCond heads of the
  teachers other than the evaluated model's);
* stratified tables by ground-truth overlap, parallax and rotation bins: n, median error,
  catastrophic (> 30 deg) rate, AUSE native vs GeoCond (paper Table "strat");
* final pose accuracy AUC@5/10/20/30 (integer-threshold variant) for four policies:
  ``ff`` (feed-forward always), ``ba`` (BA always), ``gate`` (BA where ``g`` reaches the model's
  threshold, :attr:`~geocond_core.learn.head.GeoCondModel.gate_threshold`) and
  ``oracle`` (the better of the two per pair);
* the gate's operating points: refined fraction and final AUC of "BA where ``g >= t``" for the
  thresholds ``t`` of :data:`GATE_SWEEP` (the predictor's ``gate_threshold`` parameter; choose
  it on a validation split, never on the test pairs);
* 95 % intervals of every AUSE and AUC and of the comparisons the targets are stated in
  (GeoCond minus the orbit teacher, GeoCond over native confidence, gate minus the better of
  feed-forward and BA always), by a *scene* bootstrap: the pairs of one scene share its geometry,
  so scenes, not pairs, are resampled (:func:`geocond_core.metrics.cluster_bootstrap_ci`);
* with a training table: the input coverage, the fraction of pairs whose every head input lies
  inside the range of the training pairs (a low coverage means extrapolation; a high one with a
  large error gap means the relation of error to the inputs changed);
* optionally the per-feature ablation (retrain without each feature group, 5 seeds) and a
  learning curve (retrain on N randomly drawn training scenes, the validation scenes kept).

``metrics.json`` holds ``{"n_pairs", "ause": {score: value}, "spearman": {...},
"auc": {policy: {"5", "10", "20", "30"}}, "n_flagged", "unflagged": {"n_pairs", "ause"}, "strata": [...], "gate_threshold", "gate_sweep": [...],
"intervals": {...}, "input_coverage": {...}, "ablation": {...}, "learning_curve": [...]}``.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from geocond_core.learn import baselines
from geocond_core.learn.features import FEATURE_NAMES, PSI_NAMES
from geocond_core.learn.head import GeoCondModel
from geocond_core.metrics import auc, ause, cluster_bootstrap_ci, spearman
from geocond_core.pairtable import PairTable
from geocond_core.evaluation.run_summary import backbone_flag_score
from geocond_core.learn.train import TrainConfig, train_head

__all__ = ["AUC_TAUS", "ABLATION_GROUPS", "CATASTROPHIC_DEG", "STRATA", "auc_policies", "conditioning_law", "best_gate_threshold", "gate_operating_points", "input_coverage", "evaluate", "learned_baseline_scores", "ranking_metrics", "stratified_metrics", "learning_curve", "run_ablation", "scene_intervals"]

AUC_TAUS = (5, 10, 20, 30)
#: scores also ranked on the pairs the backbone did not flag (no frame lost): GeoCond and the baselines
UNFLAGGED_SCORES = ("geocond", "native", "parallax", "inlier")
CATASTROPHIC_DEG = 30.0
GATE_THRESHOLD = 0.5
#: gate thresholds of the operating-point table (0: BA always; 1: BA only where g == 1).
GATE_SWEEP: tuple[float, ...] = tuple(round(0.1 * k, 1) for k in range(11))

#: variable -> (column, bin edges, unit); bins are [lo, hi).
STRATA: Mapping[str, tuple[str, tuple[float, ...], str]] = {
    "overlap": ("gt_overlap", (0.0, 0.01, 0.2, 0.5, 1.01), ""),
    "parallax": ("gt_parallax", (0.0, 1.0, 3.0, 10.0, 1e9), "deg"),
    "rotation": ("gt_rotation", (0.0, 30.0, 90.0, 180.01), "deg"),
}

#: ablation name -> feature names removed (paper Table "ablation").
ABLATION_GROUPS: Mapping[str, tuple[str, ...]] = {
    "- parallax": ("parallax",),
    "- covisibility": ("covisibility",),
    "- baseline": ("baseline",),
    "- relative rotation": ("rel_rotation",),
    "- camera-head correction": ("head_corr_rot", "head_corr_trans"),
    "- native confidence": ("native_conf",),
    "native confidence only": tuple(n for n in FEATURE_NAMES if n != "native_conf"),
    "geometry only": ("head_corr_rot", "head_corr_trans", "native_conf"),
}


def _finite(errors: np.ndarray, score: np.ndarray) -> np.ndarray:
    return np.isfinite(errors) & np.isfinite(score)


def ranking_metrics(errors: np.ndarray, scores: Mapping[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """``{score: {"ause", "spearman", "n"}}`` over pairs where the score is finite."""
    out = {}
    for name, s in scores.items():
        ok = _finite(errors, s)
        if ok.sum() < 2:
            continue
        out[name] = {"ause": float(ause(errors[ok], s[ok])), "spearman": float(spearman(s[ok], errors[ok])),
                     "n": int(ok.sum())}
    return out


def auc_policies(err_ff: np.ndarray, err_ba: np.ndarray, gate: np.ndarray | None,
                 threshold: float = GATE_THRESHOLD) -> dict[str, dict[str, float]]:
    """AUC@5/10/20/30 of the final pose under each refinement policy (``gate``: BA where
    ``gate >= threshold``)."""
    return {p: {str(t): float(auc(e, t)) for t in AUC_TAUS}
            for p, e in _policy_errors(err_ff, err_ba, gate, threshold).items()}


def _policy_errors(err_ff: np.ndarray, err_ba: np.ndarray, gate: np.ndarray | None,
                   threshold: float = GATE_THRESHOLD) -> dict[str, np.ndarray]:
    policies = {"ff": err_ff, "ba": err_ba, "oracle": np.minimum(err_ff, err_ba)}
    if gate is not None:
        policies["gate"] = np.where(gate >= threshold, err_ba, err_ff)
    return policies


def gate_operating_points(err_ff: np.ndarray, err_ba: np.ndarray, gate: np.ndarray,
                          thresholds: Sequence[float] = GATE_SWEEP) -> list[dict[str, Any]]:
    """``[{"threshold", "refined", "auc": {tau: AUC}}]``: the policy "BA where ``gate >= t``" for each
    threshold ``t``; ``refined`` is the fraction of pairs it sends to BA."""
    rows = []
    for t in thresholds:
        refine = gate >= t
        final = np.where(refine, err_ba, err_ff)
        rows.append({"threshold": float(t), "refined": float(refine.mean()),
                     "auc": {str(tau): float(auc(final, tau)) for tau in AUC_TAUS}})
    return rows


def best_gate_threshold(err_ff: np.ndarray, err_ba: np.ndarray, gate: np.ndarray, tau: int = 30,
                        thresholds: Sequence[float] = GATE_SWEEP) -> float:
    """The threshold of ``thresholds`` whose gate policy has the highest AUC@``tau`` on these pairs
    (meant for a validation split); among equal AUCs the highest threshold, which runs BA least."""
    rows = gate_operating_points(err_ff, err_ba, gate, thresholds)
    best = max(r["auc"][str(tau)] for r in rows)
    return max(r["threshold"] for r in rows if r["auc"][str(tau)] >= best - 1e-9)


def scene_intervals(table: PairTable, scores: Mapping[str, np.ndarray], gate: np.ndarray | None, *,
                    threshold: float = GATE_THRESHOLD, n_boot: int = 1000, confidence: float = 0.95,
                    seed: int = 0) -> dict[str, Any]:
    """Scene-bootstrap intervals of the AUSE of every score, the AUC of every policy and the
    target comparisons (see the module docstring).

    Returns ``{"n_boot", "confidence", "n_scenes", "ause": {score: [low, high]},
    "auc": {policy: {tau: [low, high]}}, "comparisons": {name: {"estimate", "low", "high"}}}``;
    the comparisons are ``ause_geocond_minus_orbit``, ``ause_geocond_over_native`` (when those
    scores exist) and ``auc30_gate_minus_best`` (when there is a gate). With a single scene the
    bounds are NaN (written as null).
    """
    e = table["err_ff"]
    ok = {name: _finite(e, s) for name, s in scores.items()}

    def ause_of(name: str) -> Callable[[np.ndarray], float]:
        def f(rows: np.ndarray) -> float:
            r = rows[ok[name][rows]]
            return float(ause(e[r], scores[name][r])) if r.size >= 2 else float("nan")
        return f

    policies = _policy_errors(e, table["err_ba"], gate, threshold)
    stats: dict[str, Callable[[np.ndarray], float]] = {f"ause/{name}": ause_of(name) for name in scores}
    for p, err in policies.items():
        for t in AUC_TAUS:
            stats[f"auc/{p}/{t}"] = lambda rows, err=err, t=t: float(auc(err[rows], t))
    if "orbit" in scores and "geocond" in scores:
        both = ok["orbit"] & ok["geocond"]

        def minus_orbit(rows: np.ndarray) -> float:
            r = rows[both[rows]]
            return float(ause(e[r], scores["geocond"][r]) - ause(e[r], scores["orbit"][r])) if r.size >= 2 else float("nan")
        stats["comparisons/ause_geocond_minus_orbit"] = minus_orbit
    if "native" in scores and "geocond" in scores:
        both_n = ok["native"] & ok["geocond"]

        def over_native(rows: np.ndarray) -> float:
            r = rows[both_n[rows]]
            if r.size < 2:
                return float("nan")
            a_native = ause(e[r], scores["native"][r])
            return float(ause(e[r], scores["geocond"][r]) / a_native) if a_native > 0 else float("nan")
        stats["comparisons/ause_geocond_over_native"] = over_native
    if gate is not None:
        stats["comparisons/auc30_gate_minus_best"] = lambda rows: float(
            auc(policies["gate"][rows], 30) - max(auc(policies["ff"][rows], 30), auc(policies["ba"][rows], 30)))
    ci = cluster_bootstrap_ci(stats, table["scene"], n_boot=n_boot, confidence=confidence, seed=seed)

    def bounds(c) -> list[float | None]:
        return [None if not np.isfinite(c.low) else c.low, None if not np.isfinite(c.high) else c.high]

    out: dict[str, Any] = {"n_boot": int(n_boot), "confidence": float(confidence), "n_scenes": len(table.scenes),
                           "ause": {}, "auc": {p: {} for p in policies}, "comparisons": {}}
    for key, c in ci.items():
        kind, *rest = key.split("/")
        if kind == "ause":
            out["ause"][rest[0]] = bounds(c)
        elif kind == "auc":
            out["auc"][rest[0]][rest[1]] = bounds(c)
        else:
            lo, hi = bounds(c)
            out["comparisons"][rest[0]] = {"estimate": c.estimate, "low": lo, "high": hi}
    return out


def stratified_metrics(table: PairTable, scores: Mapping[str, np.ndarray]) -> list[dict[str, Any]]:
    """One row per (variable, bin): n, median error, catastrophic rate, AUSE of native/geocond."""
    e = table["err_ff"]
    rows = []
    for var, (col, edges, unit) in STRATA.items():
        v = table[col]
        for lo, hi in zip(edges[:-1], edges[1:]):
            m = (v >= lo) & (v < hi) & np.isfinite(e)
            row: dict[str, Any] = {"variable": var, "bin": _bin_label(lo, hi, unit), "n": int(m.sum())}
            if m.sum() > 0:
                row["median_err"] = float(np.median(e[m]))
                row["catastrophic"] = float(np.mean(e[m] > CATASTROPHIC_DEG))
                for name in ("native", "geocond"):
                    if name in scores and m.sum() >= 5 and e[m].max() > 0:
                        row[f"ause_{name}"] = float(ause(e[m], scores[name][m]))
            rows.append(row)
    return rows


def _bin_label(lo: float, hi: float, unit: str) -> str:
    hi_s = "inf" if hi >= 1e8 else f"{hi:g}"
    return f"[{lo:g}, {hi_s}){' ' + unit if unit else ''}"


#: learned-baseline name -> teacher of a GeoCond head trained like the evaluated one.
TEACHER_HEADS: Mapping[str, str] = {"gt_head": "gt", "orbit_head": "orbit"}


def learned_baseline_scores(train_table: PairTable, eval_table: PairTable, *, max_epochs: int = 400,
                            skip_teacher: str | None = None,
                            progress: Callable[[str], None] | None = None) -> dict[str, np.ndarray]:
    """Train the learned baselines on ``train_table`` (its train/val splits) and score ``eval_table``.

    The heads of :data:`TEACHER_HEADS` (error-supervised and orbit-distilled GeoCond heads, seed 0)
    are trained except the one whose teacher is ``skip_teacher`` (the evaluated model's own)."""
    phi, psi = eval_table["phi"], eval_table["psi"]
    say = progress or (lambda _msg: None)
    nll_cfg = TrainConfig(teacher="gt", objective="nll", max_epochs=max_epochs)
    say("training 5 heteroscedastic NLL heads (ensemble; member 0 is the nll and mcdropout baseline)")
    members = [train_head(train_table, replace(nll_cfg, seed=k)).model for k in range(baselines.ENSEMBLE_SIZE)]
    out = {
        "nll": baselines.nll_log_variance(members[0], phi, psi),
        "ensemble": baselines.predictive_variance(members, phi, psi),
        "mcdropout": baselines.mc_dropout_variance(members[0], phi, psi),
    }
    for name, teacher in TEACHER_HEADS.items():
        if teacher != skip_teacher:
            say(f"training the {teacher}-teacher head")
            out[name] = train_head(train_table, TrainConfig(teacher=teacher, max_epochs=max_epochs)).model.predict(
                phi, psi).uncertainty
    return out


def run_ablation(train_table: PairTable, eval_tables: Mapping[str, PairTable], config: TrainConfig,
                 seeds: Sequence[int] = (0, 1, 2, 3, 4), *, max_epochs: int | None = None,
                 progress: Callable[[str], None] | None = None) -> dict[str, dict[str, dict[str, float]]]:
    """AUSE (mean, std over seeds, and paired delta vs the full head) per ablation and eval split."""
    say = progress or (lambda _msg: None)
    groups = {"all features": ()} | dict(ABLATION_GROUPS)
    raw: dict[str, dict[str, list[float]]] = {g: {k: [] for k in eval_tables} for g in groups}
    for group, drop in groups.items():
        for seed in seeds:
            say(f"ablation {group!r} seed {seed}")
            cfg = replace(config, seed=seed, drop_features=drop,
                          max_epochs=max_epochs if max_epochs is not None else config.max_epochs)
            model = train_head(train_table, cfg).model
            for split, t in eval_tables.items():
                u = model.predict(t["phi"], t["psi"]).uncertainty
                raw[group][split].append(float(ause(t["err_ff"], u)))
    out: dict[str, dict[str, dict[str, float]]] = {}
    for group in groups:
        out[group] = {}
        for split in eval_tables:
            vals = np.array(raw[group][split])
            delta = vals - np.array(raw["all features"][split])
            out[group][split] = {"mean": float(vals.mean()), "std": float(vals.std()),
                                 "delta": float(delta.mean())}
    return out


def input_coverage(train_table: PairTable, eval_table: PairTable) -> dict[str, Any]:
    """How much of ``eval_table`` lies inside the training inputs' range.

    The range is ``[min, max]`` per head input (``phi`` then ``psi``) over the rows of
    ``train_table.split("train")``. Returns ``{"inside": fraction of eval pairs with every input
    inside, "outside": {input name: fraction of eval pairs outside, for inputs where it is > 0}}``.
    """
    train = train_table.split("train")
    if len(train) == 0:
        raise ValueError("input coverage: the training table has no train rows")
    x_tr = np.concatenate([train["phi"], train["psi"]], axis=1)
    x = np.concatenate([eval_table["phi"], eval_table["psi"]], axis=1)
    out = (x < x_tr.min(axis=0)) | (x > x_tr.max(axis=0))
    names = FEATURE_NAMES + PSI_NAMES
    frac = out.mean(axis=0)
    return {"inside": float(1.0 - out.any(axis=1).mean()),
            "outside": {names[k]: float(frac[k]) for k in np.nonzero(frac > 0)[0]}}


def learning_curve(train_table: PairTable, eval_table: PairTable, config: TrainConfig, n_scenes: Sequence[int],
                   seeds: Sequence[int] = (0, 1, 2), *, max_epochs: int | None = None,
                   progress: Callable[[str], None] | None = None) -> list[dict[str, Any]]:
    """GeoCond AUSE on ``eval_table`` of heads trained on ``n`` of ``train_table``'s training scenes.

    For each ``n`` in ``n_scenes`` and each seed, ``n`` training scenes are drawn without
    replacement (``numpy.random.default_rng(seed)``), the validation scenes are kept for early
    stopping, and a head with ``config`` (and that seed) is trained. Returns
    ``[{"n_train_scenes", "mean", "std", "values"}]`` in the order of ``n_scenes``; a flat curve
    says that more scenes *of the training distribution* will not lower the evaluation AUSE.
    """
    say = progress or (lambda _msg: None)
    scenes = np.asarray(train_table.split("train").scenes)
    bad = [n for n in n_scenes if not 1 <= int(n) <= scenes.size]
    if bad:
        raise ValueError(f"learning curve: scene counts {bad} outside 1..{scenes.size} (training scenes available)")
    e = eval_table["err_ff"]
    rows = []
    for n in n_scenes:
        values = []
        for seed in seeds:
            say(f"learning curve: {n} training scenes, seed {seed}")
            keep = np.random.default_rng(seed).choice(scenes, int(n), replace=False)
            sub = train_table.select((train_table["split"] != "train") | np.isin(train_table["scene"], keep))
            cfg = replace(config, seed=seed, max_epochs=max_epochs if max_epochs is not None else config.max_epochs)
            u = train_head(sub, cfg).model.predict(eval_table["phi"], eval_table["psi"]).uncertainty
            values.append(float(ause(e, u)))
        v = np.array(values)
        rows.append({"n_train_scenes": int(n), "mean": float(v.mean()), "std": float(v.std()), "values": values})
    return rows


#: training-free baselines ``geocond eval --baselines`` chooses among; the orbit teacher costs K + 1
#: backbone passes per tuple on a scene folder, the cycle teacher one 2-frame pass per pair for
#: backbones other than the classical one (whose two-view estimates give it for free).
SELECTABLE_BASELINES: tuple[str, ...] = ("native", "parallax", "inlier", "orbit", "cycle")


def evaluate(table: PairTable, model: GeoCondModel, *, train_table: PairTable | None = None,
             ablation: bool = False, ablation_seeds: Sequence[int] = (0, 1, 2, 3, 4),
             max_epochs: int = 400, n_boot: int = 1000, curve_scenes: Sequence[int] = (),
             progress: Callable[[str], None] | None = None,
             baselines_kept: Sequence[str] | None = None) -> dict[str, Any]:
    """All metrics of the evaluator for ``table`` (every row is evaluated); ``n_boot`` scene-bootstrap
    replicates for the intervals (0: none); ``curve_scenes``: training-scene counts of the learning
    curve (needs ``train_table``; seeds ``ablation_seeds[:3]``). ``baselines_kept``: the training-free
    baselines to report (names of :func:`geocond_core.learn.baselines.table_scores`; default all; a
    scene folder evaluated without the orbit teacher has no ``orbit`` column values to rank)."""
    if len(table) == 0:
        raise ValueError("evaluation table has no rows")
    if int(n_boot) != n_boot or n_boot < 0:
        raise ValueError(f"n_boot: expected a non-negative integer, got {n_boot!r}")
    e = table["err_ff"]
    out_head = model.predict(table["phi"], table["psi"])
    scores = {"geocond": out_head.uncertainty} | baselines.table_scores(table)
    # the backbone's own flag as a baseline: pairs with a lost frame first, then native confidence
    lost = np.asarray(table["lost"], bool)
    scores["backbone_flag"] = backbone_flag_score(lost, scores["native"])
    if baselines_kept is not None:
        unknown = sorted(set(baselines_kept) - set(SELECTABLE_BASELINES))
        if unknown:
            raise ValueError(f"baselines: unknown {unknown}; expected some of {list(SELECTABLE_BASELINES)}")
        scores = {k: v for k, v in scores.items() if k not in SELECTABLE_BASELINES or k in baselines_kept}
    if train_table is not None:
        coverage = input_coverage(train_table, table)
        scores |= learned_baseline_scores(train_table, table, max_epochs=max_epochs, skip_teacher=model.teacher,
                                          progress=progress)
    ranking = ranking_metrics(e, scores)
    metrics: dict[str, Any] = {
        "n_pairs": int(len(table)),
        "n_scenes": len(table.scenes),
        "families": sorted(set(table["family"].tolist())),
        "model_id": model.model_id,
        "ause": {k: v["ause"] for k, v in ranking.items()},
        "spearman": {k: v["spearman"] for k, v in ranking.items()},
        "n_scored": {k: v["n"] for k, v in ranking.items()},
        "n_flagged": int(lost.sum()),
        "unflagged": {"n_pairs": int((~lost).sum()),
                      "ause": {k: v["ause"] for k, v in ranking_metrics(
                          e[~lost], {k: scores[k][~lost] for k in UNFLAGGED_SCORES if k in scores}).items()}},
        "auc": auc_policies(e, table["err_ba"], out_head.gate, model.gate_threshold),
        "strata": stratified_metrics(table, scores),
        "median_err_ff": float(np.median(e)),
        "catastrophic_rate": float(np.mean(e > CATASTROPHIC_DEG)),
        "gate_rate": float(np.mean(out_head.gate >= model.gate_threshold)),
        "ba_helps_rate": float(np.mean(table["err_ba"] < e)),
        "gate_threshold": float(model.gate_threshold),
        **({"input_coverage": coverage} if train_table is not None else {}),
        "gate_sweep": gate_operating_points(e, table["err_ba"], out_head.gate),
    }
    if n_boot:
        metrics["intervals"] = scene_intervals(table, scores, out_head.gate, threshold=model.gate_threshold,
                                               n_boot=n_boot)
    retrain = TrainConfig(teacher=model.teacher, residual=model.residual)  # the ablation's and curve's heads
    if ablation:
        if train_table is None:
            raise ValueError("the ablation retrains heads: pass train_table")
        metrics["ablation"] = run_ablation(train_table, {"eval": table}, retrain, ablation_seeds,
                                           max_epochs=max_epochs, progress=progress)
    if curve_scenes:
        if train_table is None:
            raise ValueError("the learning curve retrains heads: pass train_table")
        metrics["learning_curve"] = learning_curve(train_table, table, retrain, curve_scenes, tuple(ablation_seeds)[:3],
                                                   max_epochs=max_epochs, progress=progress)
    metrics["_scores"] = scores  # for plots; dropped before JSON
    metrics["_gate"] = out_head.gate
    return metrics


LOW_PARALLAX_DEG = 1.0
HIGH_PARALLAX_DEG = 3.0


def conditioning_law(table: PairTable, model: GeoCondModel) -> list[dict[str, Any]]:
    """The paper's Table 1 per family: n, median error below ``LOW_PARALLAX_DEG`` and at or above
    ``HIGH_PARALLAX_DEG`` ground-truth parallax, and AUSE of GeoCond vs native confidence."""
    rows = []
    for fam in sorted(set(table["family"].tolist())):
        t = table.family(fam)
        e, par = t["err_ff"], t["gt_parallax"]
        u = model.predict(t["phi"], t["psi"]).uncertainty
        low, high = par < LOW_PARALLAX_DEG, par >= HIGH_PARALLAX_DEG
        rows.append({"family": fam, "n": int(len(t)), "n_low": int(low.sum()), "n_high": int(high.sum()),
                     "err_low": float(np.median(e[low])) if low.any() else float("nan"),
                     "err_high": float(np.median(e[high])) if high.any() else float("nan"),
                     "ause_geocond": float(ause(e, u)), "ause_native": float(ause(e, t["native"]))})
    return rows
