"""Report of the tuple-stream pose-graph experiment (:mod:`geocond_core.experiments.tuple_streams`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping


from geocond_core.metrics import ause
from geocond_core.evaluation.rotation_errors import COVERAGE_DEG, UNLOCALISED_DEG
from geocond_core.evaluation.run_summary import POSE_GRAPH_LABELS
from geocond_core.reports.writer import public, pyplot, report_folder, report_header, save_figure, write_markdown, write_metrics

__all__ = ["write_tuple_stream_report"]


def write_tuple_stream_report(out_dir: str | Path, results: Mapping[str, Mapping[str, Any]], title: str,
                              command: str = "") -> dict[str, Path]:
    """``report.md`` + ``metrics.json`` for one or more runs (``{label: result}``, e.g. per backbone)."""
    paths = report_folder(out_dir)
    public_results = write_metrics(paths["metrics"], {k: public(r) for k, r in results.items()}, private=True)
    lines = report_header(title, command)
    cov = " / ".join(f"{t:g}" for t in COVERAGE_DEG)
    for label, r in public_results.items():
        c, ed = r["config"], r["edges"]
        q = r["geocond_over_best_baseline"]
        lines += [f"## {label}", "",
                  f"{r['n_streams']} streams of {c['frames']} frames ({c['family']}, {c['trajectory']} trajectories, "
                  f"seed {c['seed']}), tuples of {c['tuple_size']} frames with stride {c['stride']}, backbone "
                  f"`{c['backbone']}`, model `{r['model_id']}`: {ed['n']} published edges, {ed['n_flagged']} with a "
                  f"frame the backbone flagged lost, {100 * ed['pruned_rate']:.1f}% pruned by the predictor; median "
                  f"edge error {ed['median_err']:.2f} deg, {100 * ed['catastrophic_rate']:.1f}% > 30 deg.", "",
                  f"Edge ranking (AUSE, lower is better): GeoCond {ed['ause']['geocond']:.3f}, native confidence "
                  f"{ed['ause']['native']:.3f}, backbone flag {ed['ause']['backbone_flag']:.3f}"
                  + (f"; on the {ed['ause_unflagged']['n']} unflagged edges GeoCond "
                     f"{ed['ause_unflagged']['geocond']:.3f}, native {ed['ause_unflagged']['native']:.3f}"
                     if "geocond" in ed["ause_unflagged"] and ed["n_flagged"] else "") + ".", "",
                  f"Rotation averaging over the same {r['n_frames']} frames (every frame of every stream; a frame a "
                  f"method leaves unlocalised counts {UNLOCALISED_DEG:g} deg), 95% CI from {c['n_boot']} bootstrap "
                  "resamples of the streams:", "",
                  f"| method | median (deg) [95% CI] | mean | within {cov} deg | localised |", "|---|---|---|---|---|"]
        for m, v in r["methods"].items():
            lines.append(f"| {POSE_GRAPH_LABELS[m]} | {v['median']:.2f} [{v['low']:.2f}, {v['high']:.2f}] | "
                         f"{v['mean']:.1f} | " + " / ".join(f"{100 * v[f'within_{t:g}']:.1f}%" for t in COVERAGE_DEG)
                         + f" | {100 * v['localised']:.1f}% |")
        lines += ["", f"GeoCond-weighted / best of uniform, native-weighted, GNC-TLS (`{r['best_baseline']}`): "
                      f"{q['ratio']:.3f} [{q['low']:.3f}, {q['high']:.3f}] (target <= 0.85).", ""]
    write_markdown(paths["report"], lines)
    return paths
