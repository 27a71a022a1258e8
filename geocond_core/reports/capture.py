"""Report of the adaptive-capture experiment (:mod:`geocond_core.experiments.capture`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from geocond_core.experiments.capture import POLICIES
from geocond_core.reports.writer import public, pyplot, report_folder, report_header, save_figure, write_markdown, write_metrics


__all__ = ["write_capture_report"]


LABELS = {"oracle": "Oracle", "geocond": "GeoCond set-u", "geocond+native": "set-u + native",
          "native": "Native confidence", "backbone_flag": "Backbone flag, then native", "fixed": "Best fixed N",
          "all": "Capture all"}


def write_capture_report(out_dir: str | Path, result: Mapping[str, Any], title: str = "Adaptive capture",
                         command: str = "") -> dict[str, Path]:
    """``report.md``, ``metrics.json`` and ``capture.png`` for :func:`capture_experiment`."""
    paths = report_folder(out_dir, "capture")
    public = write_metrics(paths["metrics"], result)
    c = result["config"]
    slacks = list(result["results"])
    lines = report_header(title, command)
    lines += [f"{result['n_sequences']} capture sequences of {c['max_frames']} frames ({c['family']}, {c['trajectory']}); "
              f"model `{result['model_id']}`. Set accuracy = AUC@{c['acc_tau']} of all pairs of the set; a set matches "
              f"when its accuracy is >= (1 - slack) x the all-{c['max_frames']}-frames accuracy. Stop thresholds: "
              f"conformal at alpha = {c['alpha']:g} (delta = {c['delta']:g}) on the {c['aggregate']} pairwise "
              f"failure probability, fitted on a random {100 * c['cal_fraction']:.0f}% of the sequences and applied "
              f"to the rest; means over {c['n_trials']} splits.", "",
              *_policy_table(result["results"], slacks)]
    lines += ["", "Diagnostic without a finite-sample guarantee (plug-in: calibration miss rate <= alpha, the "
              "same splits):", "", *_policy_table(result["results_plugin"], slacks)]
    lines += ["", "Mean set accuracy by number of frames: " + ", ".join(
        f"{n}: {a:.1f}" for n, a in zip(result["frames"], result["mean_accuracy_by_frames"])), "",
        f"![capture]({paths['capture'].name})"]
    write_markdown(paths["report"], lines)

    plt = pyplot()

    fig, ax = plt.subplots(figsize=(7, 4))
    shown = [p for p in POLICIES if p in result["results"][slacks[0]]]
    x = np.arange(len(shown))
    for k, s in enumerate(slacks):
        ax.bar(x + (k - 0.5) * 0.38, [result["results"][s][p]["frames"] for p in shown], 0.38, label=f"slack {s}")
    ax.set_xticks(x, [LABELS[p] for p in shown], rotation=20, ha="right")
    ax.set_ylabel("frames captured (mean)")
    ax.set_title("Adaptive capture")
    ax.legend()
    save_figure(fig, paths["capture"])
    return paths


def _policy_table(results: Mapping[str, Any], slacks: list[str]) -> list[str]:
    """Markdown rows: per policy, frames used, match rate and accuracy at each slack."""
    lines = ["| policy | " + " | ".join(f"frames (slack {s}) | match rate | accuracy" for s in slacks) + " |",
             "|---" * (1 + 3 * len(slacks)) + "|"]
    for p in (p for p in POLICIES if p in results[slacks[0]]):
        cells = [f"{r['frames']:.2f} | {100 * r['match_rate']:.0f}% | {r['accuracy']:.1f}"
                 for r in (results[s][p] for s in slacks)]
        lines.append(f"| {LABELS[p]} | " + " | ".join(cells) + " |")
    return lines
