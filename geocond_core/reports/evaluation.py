"""Report of an offline evaluation (:func:`geocond_core.evaluation.evaluate.evaluate`): report.md, metrics.json and plots; the covariance-consistency section."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from geocond_core.metrics import auc, ause, sparsification_curve, spearman
from geocond_core.pairtable import PairTable
from geocond_core.evaluation.covariance_consistency import COVARIANCE_TARGETS
from geocond_core.evaluation.evaluate import AUC_TAUS, CATASTROPHIC_DEG
from geocond_core.reports.writer import public, pyplot, report_folder, report_header, save_figure, write_markdown, write_metrics

__all__ = ["write_report"]


def _fmt(x: Any, nd: int = 3) -> str:
    return "-" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.{nd}f}"


def _fmt_interval(bounds: Sequence[float | None] | None, nd: int = 3, signed: bool = False) -> str:
    if bounds is None or any(b is None or not np.isfinite(b) for b in bounds):
        return "-"
    sign = "+" if signed else ""
    return f"[{bounds[0]:{sign}.{nd}f}, {bounds[1]:{sign}.{nd}f}]"


#: metrics.json comparison name -> (report label, decimals, signed: a difference, not a ratio).
COMPARISON_LABELS: Mapping[str, tuple[str, int, bool]] = {
    "ause_geocond_minus_orbit": ("AUSE GeoCond - orbit teacher", 3, True),
    "ause_geocond_over_native": ("AUSE GeoCond / native confidence", 2, False),
    "auc30_gate_minus_best": ("AUC@30 gate - max(ff, ba)", 2, True),
}


def write_report(out_dir: str | Path, metrics: Mapping[str, Any], table: PairTable, title: str,
                 command: str = "") -> dict[str, Path]:
    """Write ``report.md``, ``metrics.json`` and PNG plots into ``out_dir``; returns the paths."""
    scores = metrics.get("_scores", {})
    paths = report_folder(out_dir)
    public = write_metrics(paths["metrics"], metrics)
    paths |= _plots(paths["report"].parent, table, scores)
    lines = report_header(title, command)
    lines += [f"{public['n_pairs']} pairs from {public['n_scenes']} scenes ({', '.join(public['families'])}); "
              f"model `{public['model_id']}`. Median feed-forward error {public['median_err_ff']:.2f} deg, "
              f"{100 * public['catastrophic_rate']:.1f}% catastrophic (> {CATASTROPHIC_DEG:g} deg); BA helps on "
              f"{100 * public['ba_helps_rate']:.1f}% of pairs, the gate refines {100 * public['gate_rate']:.1f}%."
              + (f" {100 * public['input_coverage']['inside']:.1f}% of the pairs have every head input inside the "
                 f"range of the training pairs." if "input_coverage" in public else ""), ""]
    iv = public.get("intervals")
    ci_head = f" {100 * iv['confidence']:g}% CI |" if iv else ""
    if iv:
        lines += [f"Intervals: {100 * iv['confidence']:g}% percentile intervals of a scene bootstrap ({iv['n_boot']} "
                  f"replicates over the {iv['n_scenes']} scenes; pairs of one scene are resampled together).", ""]
    lines += ["## Uncertainty ranking (AUSE lower is better)", "", "| score | AUSE |" + ci_head + " Spearman | n |",
              "|---|---|" + ("---|" if iv else "") + "---|---|"]
    for name in sorted(public["ause"], key=public["ause"].get):
        ci = f" {_fmt_interval(iv['ause'].get(name))} |" if iv else ""
        lines.append(f"| {name} | {_fmt(public['ause'][name])} |{ci} {_fmt(public['spearman'][name])} | "
                     f"{public['n_scored'][name]} |")
    if "unflagged" in public:
        un = public["unflagged"]
        lines += ["", f"`backbone_flag` is the backbone's own ranking (pairs with a frame it flagged lost first, "
                      f"then native confidence); {public['n_flagged']} of {public['n_pairs']} pairs are flagged. On the "
                      f"{un['n_pairs']} unflagged pairs: " + ", ".join(f"{k} {_fmt(v)}" for k, v in sorted(
                          un["ause"].items(), key=lambda kv: kv[1])) + " (AUSE)."]
    lines += ["", "## Final pose AUC (integer thresholds, higher is better)", "",
              "| policy | " + " | ".join(f"AUC@{t}" for t in AUC_TAUS) + " |" + (" AUC@30" + ci_head if iv else ""),
              "|---" * (len(AUC_TAUS) + 1 + bool(iv)) + "|"]
    for policy, row in public["auc"].items():
        ci = f" {_fmt_interval(iv['auc'][policy].get('30'), 1)} |" if iv else ""
        lines.append(f"| {policy} | " + " | ".join(_fmt(row[str(t)], 1) for t in AUC_TAUS) + " |" + ci)
    if iv and iv["comparisons"]:
        lines += ["", "## Comparisons", "", "| quantity | estimate |" + ci_head, "|---|---|---|"]
        for name, c in iv["comparisons"].items():
            label, nd, signed = COMPARISON_LABELS.get(name, (name, 3, True))
            est = f"{c['estimate']:{'+' if signed else ''}.{nd}f}"
            lines.append(f"| {label} | {est} | {_fmt_interval([c['low'], c['high']], nd, signed=signed)} |")
    if "gate_sweep" in public:
        lines += ["", f"## Gate operating points (BA where g >= threshold; the policy above uses "
                      f"{public['gate_threshold']:g})", "", "| threshold | refined | AUC@10 | AUC@30 |", "|---|---|---|---|"]
        for r in public["gate_sweep"]:
            lines.append(f"| {r['threshold']:.1f} | {100 * r['refined']:.1f}% | {r['auc']['10']:.1f} | {r['auc']['30']:.1f} |")
    lines += ["", "## Stratified by ground-truth conditioning", "",
              "| variable | bin | n | median err (deg) | catastrophic | AUSE native | AUSE GeoCond |",
              "|---|---|---|---|---|---|---|"]
    for r in public["strata"]:
        lines.append(f"| {r['variable']} | {r['bin']} | {r['n']} | {_fmt(r.get('median_err'), 2)} | "
                     f"{_fmt(r.get('catastrophic'), 2)} | {_fmt(r.get('ause_native'))} | {_fmt(r.get('ause_geocond'))} |")
    if "ablation" in public:
        lines += ["", "## Per-feature ablation (AUSE, mean +- std over seeds; delta vs all features)", "",
                  "| input set | AUSE | delta |", "|---|---|---|"]
        for group, per_split in public["ablation"].items():
            r = per_split["eval"]
            lines.append(f"| {group} | {r['mean']:.3f} +- {r['std']:.3f} | {r['delta']:+.3f} |")
    if "learning_curve" in public:
        lines += ["", "## Learning curve (GeoCond AUSE of heads trained on N training scenes, mean +- std over "
                      "seeds; validation scenes kept)", "", "| training scenes | AUSE |", "|---|---|"]
        for r in public["learning_curve"]:
            lines.append(f"| {r['n_train_scenes']} | {r['mean']:.3f} +- {r['std']:.3f} |")
    lines += ["", "## Plots", ""] + [f"![{k}]({p.name})" for k, p in paths.items() if p.suffix == ".png"]
    write_markdown(paths["report"], lines)
    return paths


def _plots(out_dir: Path, table: PairTable, scores: Mapping[str, np.ndarray]) -> dict[str, Path]:
    plt = pyplot()

    e = table["err_ff"]
    fractions = np.linspace(0.0, 0.9, 46)
    paths = {}
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(*sparsification_curve(e, e, fractions), "k--", label="oracle")
    for name in ("geocond", "native", "parallax", "inlier", "orbit", "ensemble"):
        if name in scores and np.isfinite(scores[name]).all():
            ax.plot(*sparsification_curve(e, scores[name], fractions), label=name)
    ax.set_xlabel("fraction of pairs removed")
    ax.set_ylabel("mean pose error of kept pairs (deg)")
    ax.set_title("Sparsification curves")
    ax.legend()
    paths["sparsification"] = out_dir / "sparsification.png"
    save_figure(fig, paths["sparsification"])

    # gt_parallax is NaN where the scene folder has no depth files: plot the pairs that have it, none if none
    has_par = np.isfinite(table["gt_parallax"]) & np.isfinite(e)
    if not has_par.any():
        return paths
    fig, ax = plt.subplots(figsize=(6, 4))
    par = np.maximum(table["gt_parallax"][has_par], 1e-2)
    e = e[has_par]
    ax.scatter(par, np.maximum(e, 1e-2), s=5, alpha=0.4, label="pairs")
    edges = np.logspace(-2, 2, 13)
    idx = np.digitize(par, edges)
    med = [(np.sqrt(edges[k - 1] * edges[k]), np.median(e[idx == k])) for k in range(1, len(edges)) if (idx == k).sum() >= 5]
    if med:
        ax.plot(*zip(*med), "r-o", label="median")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("ground-truth parallax (deg)")
    ax.set_ylabel("feed-forward pose error (deg)")
    ax.set_title("Error vs parallax")
    ax.legend()
    paths["error_vs_parallax"] = out_dir / "error_vs_parallax.png"
    save_figure(fig, paths["error_vs_parallax"])
    return paths


def covariance_report_lines(consistency: Mapping[str, Any], extra: Mapping[str, Any] | None = None,
                            heading: bool = True) -> list[str]:
    """Markdown section of :func:`covariance_consistency` (``extra``: more ``{name: block metrics}`` rows;
    ``heading=False``: the table alone)."""
    rows = [(f"{split} / {grp}", r) for split, res in consistency.items() for grp, r in res.items()
            if not grp.startswith("_")]
    rows += list((extra or {}).items())
    lo, hi = COVARIANCE_TARGETS["nees_median"]
    clo, chi = COVARIANCE_TARGETS["coverage95"]
    head = ["## Edge covariance consistency (trusted edges: KEEP / REFINE)", "",
            f"NEES of the recommended pose's error under the calibrated covariance; targets: median in [{lo}, {hi}] "
            f"(chi2(3) median 2.37, chi2(2) median 1.39), 95 % ellipsoid coverage in [{clo}, {chi}].", "",
            "Gating: of the edges off by more than 2 deg in rotation (10 deg in direction), the fraction outside "
            "the 95 % ellipsoid (rejected by a Mahalanobis gate), and of the others the fraction inside.", "",
            "Direction columns: the edges whose ground-truth camera centres coincide (a pure rotation) have no "
            "translation direction and are left out (their number in brackets after n).", ""]
    lines = (head if heading else []) + [
             "| rows | n | rotation NEES median | rotation 95 % coverage | direction NEES median | direction 95 % coverage "
             "| rotation error p50 / p95 (deg) | direction error p50 / p95 (deg) | rotation gate: gross / rejected / "
             "others accepted | direction gate: gross / rejected / others accepted |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in rows:
        if not r.get("n"):
            continue
        ro, di = r["rotation"], r["direction"]
        n = r["n"] if di.get("n", r["n"]) == r["n"] else f"{r['n']} ({r['n'] - di['n']})"
        lines.append(f"| {name} | {n} | {ro['nees_median']:.2f} | {ro['coverage95']:.3f} | "
                     f"{di['nees_median']:.2f} | {di['coverage95']:.3f} | "
                     f"{ro.get('error_deg_p50', float('nan')):.2f} / {ro.get('error_deg_p95', float('nan')):.2f} | "
                     f"{di.get('error_deg_p50', float('nan')):.2f} / {di.get('error_deg_p95', float('nan')):.2f} | "
                     + " | ".join(f"{b.get('n_gross', 0)} / {b.get('gate_rejected', float('nan')):.2f} / "
                                  f"{b.get('gate_accepted', float('nan')):.3f}" for b in (ro, di)) + " |")
    pf = [(name, r) for name, r in rows if r.get("n") and "p_fail_gross" in r["rotation"]]
    if pf and heading:  # (the same edges' probabilities whatever the covariance: once per report)
        lines += ["", "The predictor's failure probability (`failure_probability`, P(e > 30 deg)) of the same edges, "
                  "median over the gross ones (off by more than 2 deg in rotation / 10 deg in direction) and over "
                  "the others: a back-end can down-weight or gate on it where the covariance cannot.", "",
                  "| rows | rotation: gross / p_fail gross / p_fail others | direction: gross / p_fail gross / "
                  "p_fail others |", "|---|---|---|"]
        lines += [f"| {name} | " + " | ".join(f"{b['n_gross']} / {b['p_fail_gross']:.3f} / {b['p_fail_others']:.3f}"
                                              for b in (r["rotation"], r["direction"])) + " |" for name, r in pf]
    return lines


def covariance_plots(out_dir: str | Path, consistency: Mapping[str, Any]) -> dict[str, Path]:
    """``covariance_coverage.png`` (observed vs nominal coverage per split and block) and
    ``covariance_nees.png`` (NEES histograms with the chi2 densities)."""
    plt = pyplot()
    from scipy.stats import chi2

    paths = report_folder(out_dir, "covariance_coverage", "covariance_nees")
    paths = {k: paths[k] for k in ("covariance_coverage", "covariance_nees")}
    fig, axes = plt.subplots(1, 2, figsize=(9, 4))
    for ax, block in zip(axes, ("rotation", "direction")):
        ax.plot([0, 1], [0, 1], "k--", lw=1, label="ideal")
        for split, res in consistency.items():
            c = res["all"][block]["curve"]
            ax.plot(c["levels"], c["coverage"], "-o", ms=3, label=f"{split} (n={res['all']['n']})")
        ax.set_title(f"{block} ({res['all'][block]['dof']} dof)")
        ax.set_xlabel("nominal chi2 probability")
        ax.set_ylabel("fraction of edges inside the ellipsoid")
        ax.legend(fontsize=8)
    save_figure(fig, paths["covariance_coverage"])
    fig, axes = plt.subplots(1, 2, figsize=(9, 4))
    for ax, (block, dof) in zip(axes, (("rotation", 3), ("direction", 2))):
        bins = np.logspace(-3, 3, 40)
        for split, res in consistency.items():
            v = np.asarray(res["_nees"][block])
            ax.hist(np.clip(v, 1e-3, 1e3), bins=bins, density=True, histtype="step", label=split)
        xs = np.logspace(-3, 3, 200)
        ax.plot(xs, chi2.pdf(xs, dof), "k--", lw=1, label=f"chi2({dof})")
        ax.set_xscale("log")
        ax.set_xlabel(f"{block} NEES")
        ax.legend(fontsize=8)
    save_figure(fig, paths["covariance_nees"])
    return paths
