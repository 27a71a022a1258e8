"""Report of the streaming frame-reduction experiment (:mod:`geocond_core.experiments.streaming`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from geocond_core.experiments.streaming import EXPERIMENT_POLICIES
from geocond_core.reports.writer import public, pyplot, report_folder, report_header, save_figure, write_markdown, write_metrics


__all__ = ["write_streaming_report"]


LABELS = {"uniform": "Uniform every k-th", "reservoir": "Reservoir random", "overlap": "Overlap heuristic",
          "native": "Native confidence", "backbone_flag": "Backbone flag, then native", "fusion": "u + native fusion", "uncertainty": "GeoCond u-eviction",
          "offline": "Offline min-u ceiling"}


def write_streaming_report(out_dir: str | Path, result: Mapping[str, Any], title: str = "Streaming frame reduction",
                           command: str = "") -> dict[str, Path]:
    """``report.md``, ``metrics.json`` and ``streaming.png`` for :func:`streaming_experiment`."""
    paths = report_folder(out_dir, "streaming")
    write_metrics(paths["metrics"], result, private=True)
    c = result["config"]
    ds = [f"{d:g}" for d in c["discards"]]
    lines = report_header(title, command)
    lines += [f"{result['n_streams']} streams of {c['stream_length']} frames ({c['family']}, {c['trajectory']}); model "
              f"`{result['model_id']}`. Entries: median pose error (deg) over the pairs of the kept frames' backbone "
              "pass, pooled over streams, with the mean largest uncovered gap (fraction of the stream) in parentheses.",
              "", "| policy | " + " | ".join(f"{100 * float(d):.0f}% discard" for d in ds) + " |",
              "|---" * (1 + len(ds)) + "|"]
    f = result["full"]
    lines.append("| Full set (no discard) | " + " | ".join(
        f"{f['median_err']:.1f} (0.00)" for _ in ds) + " |")
    for pol in EXPERIMENT_POLICIES:
        row = result["policies"][pol]
        lines.append(f"| {LABELS[pol]} | " + " | ".join(f"{row[d]['median_err']:.1f} ({row[d]['gap']:.2f})" for d in ds)
                     + " |")
    lines += ["", "Catastrophic (> 30 deg) pair rate:", "", "| policy | " + " | ".join(ds) + " |",
              "|---" * (1 + len(ds)) + "|"]
    for pol in EXPERIMENT_POLICIES:
        row = result["policies"][pol]
        lines.append(f"| {LABELS[pol]} | " + " | ".join(f"{row[d]['catastrophic']:.2f}" for d in ds) + " |")
    lines += ["", f"![streaming]({paths['streaming'].name})"]
    write_markdown(paths["report"], lines)

    plt = pyplot()

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    x = np.arange(len(ds))
    w = 0.8 / len(EXPERIMENT_POLICIES)
    for k, pol in enumerate(EXPERIMENT_POLICIES):
        row = result["policies"][pol]
        axes[0].bar(x + (k - len(EXPERIMENT_POLICIES) / 2 + 0.5) * w, [row[d]["median_err"] for d in ds], w,
                    label=LABELS[pol])
        axes[1].bar(x + (k - len(EXPERIMENT_POLICIES) / 2 + 0.5) * w, [row[d]["gap"] for d in ds], w,
                    label=LABELS[pol])
    for ax, lab in zip(axes, ("median pose error (deg)", "largest uncovered gap")):
        ax.set_xticks(x, [f"{100 * float(d):.0f}% discard" for d in ds])
        ax.set_ylabel(lab)
    axes[0].axhline(f["median_err"], color="k", ls="--", lw=1)
    axes[1].legend(fontsize=7, loc="upper left")
    save_figure(fig, paths["streaming"])
    return paths
