"""Reports of the calibration and conformal-curation experiments (:mod:`geocond_core.experiments.curation`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from geocond_core.metrics import auroc, brier, ece
from geocond_core.reports.writer import public, pyplot, report_folder, report_header, save_figure, write_markdown, write_metrics

__all__ = ["write_calibration_report", "write_curation_report"]


def write_calibration_report(out_dir: str | Path, result: Mapping[str, Any], title: str = "Calibration of P(e > tau)",
                             command: str = "") -> dict[str, Path]:
    """``report.md``, ``metrics.json`` and ``reliability.png`` for :func:`calibration_table`."""
    paths = report_folder(out_dir, "reliability")
    write_metrics(paths["metrics"], result)
    tau = result["tau_deg"]
    lines = report_header(title, command)
    src = result["calibration"]["source"]
    lines += [f"Platt scaling of P(e > {tau:g} deg): GeoCond from {src['geocond']}; native from {src['native']}. "
              f"ECE with {result['n_bins']} equal-width bins; AUROC with a bootstrap 95% CI.", "",
              "| eval set | pairs | failure rate | score | ECE | Brier | AUROC [95% CI] |", "|---|---|---|---|---|---|---|"]
    for name, row in result["rows"].items():
        for s in ("native", "geocond"):
            m = row[s]
            ci = f" [{m['auroc_low']:.2f}, {m['auroc_high']:.2f}]" if "auroc_low" in m else ""
            lines.append(f"| {name} ({', '.join(row['families'])}) | {m['n']} | {m['failure_rate']:.3f} | {s} | "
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
        for s, style in (("native", "s-"), ("geocond", "o-")):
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
              "| alpha | native yield | GeoCond yield | oracle yield | native risk | GeoCond risk | oracle risk | "
              "GeoCond / native |", "|---|---|---|---|---|---|---|---|"]
    sc = result["scores"]
    for a in result["alphas"]:
        k = str(a)
        n, g, o = sc["native"][k], sc["geocond"][k], sc["oracle"][k]
        ratio = g["yield"] / n["yield"] if n["yield"] > 0 else float("inf")
        lines.append(f"| {a:g} | {100 * n['yield']:.1f}% | {100 * g['yield']:.1f}% | {100 * o['yield']:.1f}% | "
                     f"{n['risk']:.3f} | {g['risk']:.3f} | {o['risk']:.3f} | {ratio:.2f}x |")
    lines += ["", "Risk = catastrophic rate among kept held-out pairs (0 when none is kept); worst trial and "
              "fraction of trials above alpha:", "", "| alpha | score | max risk | P(risk > alpha) |", "|---|---|---|---|"]
    for a in result["alphas"]:
        for s in ("native", "geocond", "oracle"):
            m = sc[s][str(a)]
            lines.append(f"| {a:g} | {s} | {m['risk_max']:.3f} | {m['exceed_rate']:.2f} |")
    lines += ["", f"![curation]({paths['curation'].name})"]
    write_markdown(paths["report"], lines)

    plt = pyplot()

    fig, ax = plt.subplots(figsize=(6, 4))
    x = np.arange(len(result["alphas"]))
    for k, s in enumerate(("native", "geocond", "oracle")):
        ax.bar(x + (k - 1) * 0.27, [100 * sc[s][str(a)]["yield"] for a in result["alphas"]], 0.27, label=s)
    ax.set_xticks(x, [f"alpha={a:g}" for a in result["alphas"]])
    ax.set_ylabel("yield (% of held-out pairs kept)")
    ax.set_title("Conformal curation")
    ax.legend()
    save_figure(fig, paths["curation"])
    return paths
