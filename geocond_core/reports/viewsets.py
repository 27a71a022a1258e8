"""Report of the pose-graph (view-set) experiment (:mod:`geocond_core.experiments.viewsets`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from geocond_core.experiments.viewsets import METHODS
from geocond_core.reports.writer import public, pyplot, report_folder, report_header, save_figure, write_markdown, write_metrics


__all__ = ["write_posegraph_report"]


LABELS = {"uniform": "uniform", "native": "native-confidence weighted", "geocond": "GeoCond weighted",
          "geocond_tree": "GeoCond-selected tree", "random_tree": "random tree", "gnc": "GNC-TLS",
          "gnc_geocond": "GNC-TLS + GeoCond weights", "oracle": "oracle weights"}


def write_posegraph_report(out_dir: str | Path, result: Mapping[str, Any], title: str = "Pose-graph fusion",
                           command: str = "") -> dict[str, Path]:
    """``report.md``, ``metrics.json`` and ``posegraph.png`` (bar plot with 95% CIs)."""
    paths = report_folder(out_dir, "posegraph")
    public = write_metrics(paths["metrics"], result)
    c = result["config"]
    ed = result["edges"]
    lines = report_header(title, command)
    lines += [f"{result['n_sets']} view sets of N = {c['n_views']} frames ({c['family']}, {c['trajectory']} trajectories "
              f"of {c['frames_per_scene']} poses, seed {c['seed']}); per-pair head inputs: `{c['features']}` passes; "
              f"model `{result['model_id']}`. {ed['n']} edges, {100 * ed['valid_rate']:.1f}% estimated; of those "
              f"{100 * ed['rot_fail_rate_valid']:.1f}% have a rotation error > 30 deg (median "
              f"{ed['median_rot_err_valid']:.2f} deg). Spearman with the edge rotation error: u "
              f"{ed['spearman_u_rot']:.3f}, native {ed['spearman_native_rot']:.3f}; AUROC of rotation failure: u "
              f"{ed['auroc_u_rot30']:.3f}, native {ed['auroc_native_rot30']:.3f}.", "",
              f"Weights: GeoCond w = exp(-{result['gamma_u']:.3f} u), native w = exp(-{result['slope_native']:.3f} s) "
              "(Platt slopes unless gamma was set). Median over all nodes, 95% CI from "
              f"{c['n_boot']} bootstrap resamples of the view sets; backbone `{c.get('backbone', 'classical')}`. Every "
              f"method is scored on all {result['n_nodes']} nodes: a node outside the largest component of the "
              f"edges a method used counts 180 deg ({result['n_nodes_unconstrained']} nodes are unlocalised even "
              "for uniform).", "",
              "| method | median rot. error (deg) [95% CI] | mean | within 5 / 10 deg | ratio to uniform [95% CI] | "
              "sets better / worse |",
              "|---|---|---|---|---|---|"]
    for m in METHODS:
        r = result["methods"][m]
        q = result["ratios"].get(f"{m}/uniform")
        qs = f"{q['ratio']:.3f} [{q['low']:.3f}, {q['high']:.3f}] | {100 * q['sets_better']:.0f}% / {100 * q['sets_worse']:.0f}%" \
            if q else "1 | -"
        cov = f"{100 * r.get('within_5', float('nan')):.1f}% / {100 * r.get('within_10', float('nan')):.1f}%"
        lines.append(f"| {LABELS[m]} | {r['median']:.2f} [{r['low']:.2f}, {r['high']:.2f}] | {r['mean']:.2f} | {cov} | "
                     f"{qs} |")
    lines += ["", f"![posegraph]({paths['posegraph'].name})"]
    write_markdown(paths["report"], lines)

    plt = pyplot()

    fig, ax = plt.subplots(figsize=(8, 4))
    meds = [result["methods"][m]["median"] for m in METHODS]
    lo = [result["methods"][m]["median"] - result["methods"][m]["low"] for m in METHODS]
    hi = [result["methods"][m]["high"] - result["methods"][m]["median"] for m in METHODS]
    colours = ["0.6", "tab:orange", "tab:blue", "tab:cyan", "0.8", "tab:olive", "tab:green", "k"]
    ax.bar(np.arange(len(METHODS)), meds, yerr=[lo, hi], capsize=4, color=colours)
    ax.set_xticks(np.arange(len(METHODS)), [LABELS[m] for m in METHODS], rotation=30, ha="right")
    ax.set_ylabel("median global rotation error (deg)")
    ax.set_title(f"Rotation averaging, N = {c['n_views']}, {result['n_sets']} view sets ({c['family']})")
    save_figure(fig, paths["posegraph"])
    return paths
