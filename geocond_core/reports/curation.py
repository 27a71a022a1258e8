"""Reports of the calibration and conformal-curation experiments (:mod:`geocond_core.experiments.curation`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from geocond_core.metrics import auroc, brier, ece
from geocond_core.reports.writer import public, pyplot, report_folder, report_header, save_figure, write_markdown, write_metrics

__all__ = ["write_calibration_report", "write_curation_report"]

#: the curation scores in report order (those present are shown)
_CURATION_SCORES = ("native", "backbone_flag", "geocond", "oracle")


def write_calibration_report(out_dir: str | Path, result: Mapping[str, Any], title: str = "Calibration of P(e > tau)",
                             command: str = "") -> dict[str, Path]:
    """``report.md``, ``metrics.json`` and ``reliability.png`` for :func:`calibration_table`."""
    paths = report_folder(out_dir, "reliability")
    write_metrics(paths["metrics"], result)
    tau = result["tau_deg"]
    lines = report_header(title, command)
    src = result["calibration"]["source"]
    lines += [f"Platt scaling of P(e > {tau:g} deg): GeoCond from {src['geocond']}; native from {src['native']}. "
              "backbone_flag is the backbone's own signals as a probability (a pair with a frame it flagged lost: "
              "the calibration split's failure rate of flagged pairs; others: native, Platt-scaled on the unflagged "
              "pairs; equal to native when nothing is flagged); \"unflagged\" rows: the pairs the backbone did not "
              f"flag. ECE with {result['n_bins']} equal-width bins; AUROC with a bootstrap 95% CI.", "",
              "| eval set | pairs | flagged | failure rate | score | ECE | Brier | AUROC [95% CI] |",
              "|---|---|---|---|---|---|---|---|"]
    for name, row in result["rows"].items():
        label = f"{name} ({', '.join(row['families'])})"
        sets = [(label, row, ("native", "backbone_flag", "geocond"), row.get("n_flagged", 0))]
        if "unflagged" in row:
            sets.append((f"{label}, unflagged", row["unflagged"], ("native", "geocond"), 0))
        for lab, r, scores, n_flag in sets:
            for s in (x for x in scores if x in r):
                m = r[s]
                ci = f" [{m['auroc_low']:.2f}, {m['auroc_high']:.2f}]" if "auroc_low" in m else ""
                lines.append(f"| {lab} | {m['n']} | {n_flag} | {m['failure_rate']:.3f} | {s} | "
                             f"{m['ece']:.3f} | {m['brier']:.3f} | {m['auroc']:.3f}{ci} |")
    lines += ["", f"![reliability]({paths['reliability'].name})"]
    write_markdown(paths["report"], lines)
    _reliability_plot(paths["reliability"], result.get("_curves", {}))
    return paths


def _reliability_plot(path: Path, curves: Mapping[str, Any]) -> None:
    plt = pyplot()

    n = max(len(curves), 1)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 4), squeeze=False)
    for ax, (name, c) in zip(axes[0], curves.items()):
        ax.plot([0, 1], [0, 1], "k--", lw=1)
        for s, style in (("native", "s-"), ("backbone_flag", "^-"), ("geocond", "o-")):
            if s in c:
                ax.plot(c[s]["conf"], c[s]["freq"], style, label=s)
        ax.set_title(name)
        ax.set_xlabel("predicted P(e > tau)")
        ax.set_ylabel("observed failure rate")
        ax.legend()
    save_figure(fig, path)


def write_curation_report(out_dir: str | Path, result: Mapping[str, Any], title: str = "Conformal pseudo-label curation",
                          command: str = "") -> dict[str, Path]:
    """``report.md``, ``metrics.json`` and ``curation.png`` for :func:`curation_experiment`."""
    paths = report_folder(out_dir, "curation")
    write_metrics(paths["metrics"], result)
    lines = report_header(title, command)
    lines += [f"{result['n_pairs']} pairs from {result['n_groups']} scenes "
              f"({', '.join(result.get('families', []))}), {100 * result['failure_rate']:.1f}% catastrophic "
              f"(e > {result['tau_deg']:g} deg). Each of {result['n_trials']} trials fits the split-conformal threshold "
              f"(delta = {result['delta']:g}) on a random {100 * result['cal_fraction']:.0f}% of the scenes "
              f"(~{result['n_cal_mean']:.0f} pairs) and measures yield and realised risk on the other scenes "
              f"(~{result['n_test_mean']:.0f} pairs); means over trials.", "",
              f"{result.get('n_flagged', 0)} pairs have a frame the backbone flagged lost; backbone_flag is its own "
              "signals as a probability (see the calibration report).", ""]
    sc = result["scores"]
    lines += _yield_table(result, _CURATION_SCORES)
    if "unflagged" in result:
        u = result["unflagged"]
        lines += ["", f"On the {u['n_pairs']} pairs the backbone did not flag ({100 * u['failure_rate']:.1f}% catastrophic):", ""]
        lines += _yield_table(u, ("native", "geocond", "oracle"))
    lines += ["", "Risk = catastrophic rate among kept held-out pairs (0 when none is kept); worst trial and "
              "fraction of trials above alpha:", "", "| alpha | score | max risk | P(risk > alpha) |", "|---|---|---|---|"]
    for a in result["alphas"]:
        for s in (x for x in _CURATION_SCORES if x in sc):
            m = sc[s][str(a)]
            lines.append(f"| {a:g} | {s} | {m['risk_max']:.3f} | {m['exceed_rate']:.2f} |")
    lines += ["", f"![curation]({paths['curation'].name})"]
    write_markdown(paths["report"], lines)

    plt = pyplot()

    fig, ax = plt.subplots(figsize=(6, 4))
    x = np.arange(len(result["alphas"]))
    shown = [s for s in _CURATION_SCORES if s in sc]
    w = 0.8 / len(shown)
    for k, s in enumerate(shown):
        ax.bar(x + (k - (len(shown) - 1) / 2) * w, [100 * sc[s][str(a)]["yield"] for a in result["alphas"]], w, label=s)
    ax.set_xticks(x, [f"alpha={a:g}" for a in result["alphas"]])
    ax.set_ylabel("yield (% of held-out pairs kept)")
    ax.set_title("Conformal curation")
    ax.legend()
    save_figure(fig, paths["curation"])
    return paths


def _yield_table(result: Mapping[str, Any], scores: tuple[str, ...]) -> list[str]:
    """Yield and risk per alpha of ``scores`` (those present), and each one's yield over native's."""
    sc = result["scores"]
    shown = [s for s in scores if s in sc]
    lines = ["| alpha | " + " | ".join(f"{s} yield" for s in shown) + " | " + " | ".join(f"{s} risk" for s in shown)
             + " | GeoCond / native |", "|---" * (2 * len(shown) + 2) + "|"]
    for a in result["alphas"]:
        k = str(a)
        n, g = sc["native"][k], sc["geocond"][k]
        ratio = g["yield"] / n["yield"] if n["yield"] > 0 else float("inf")
        lines.append(f"| {a:g} | " + " | ".join(f"{100 * sc[s][k]['yield']:.1f}%" for s in shown) + " | "
                     + " | ".join(f"{sc[s][k]['risk']:.3f}" for s in shown) + f" | {ratio:.2f}x |")
    return lines
