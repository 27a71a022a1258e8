"""Reports of the covariance checks: consistency (NEES, coverage) of the learned edge covariance on a
pair table, and the full-pose fusion ATE comparison (:mod:`geocond_core.experiments.fusion`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from geocond_core.experiments.fusion import SETTINGS
from geocond_core.reports.evaluation import covariance_plots, covariance_report_lines
from geocond_core.reports.writer import (public, pyplot, report_folder, report_header, save_figure, write_markdown,
                                         write_metrics)

__all__ = ["write_covariance_report", "write_fusion_report"]


def write_covariance_report(out_dir: str | Path, res: Mapping[str, Any], model_id: str, scales: Mapping[str, float],
                            title: str, command: str = "", ba_scales: Mapping[str, float] | None = None,
                            learned_only: Mapping[str, Any] | None = None,
                            ba_source: str = "hessian") -> dict[str, Path]:
    """``report.md``, ``metrics.json`` and the NEES / coverage plots of
    :func:`geocond_core.evaluation.covariance_consistency.covariance_consistency` (``res``: per split; ``learned_only``:
    the same for the model without ``ba_scales``, a second table; ``ba_source``: the BA variances ``ba_scales``
    apply to, :data:`geocond_core.control.covariance.BA_SOURCES`)."""
    paths = report_folder(out_dir)
    plots = covariance_plots(out_dir, res)
    write_metrics(paths["metrics"], {"covariance": {s: public(r) for s, r in res.items()}, "scales": dict(scales),
                                     "ba_scales": dict(ba_scales) if ba_scales else None,
                                     "ba_source": ba_source if ba_scales else None, "model_id": model_id,
                                     "learned_only": {s: public(r) for s, r in (learned_only or {}).items()} or None},
                  private=True)
    lines = report_header(title, command)
    lines += [f"Head `{model_id}`; calibration scales (fitted on the val split): "
              + ", ".join(f"{k} {v:.3g}" for k, v in scales.items()) + "."]
    if ba_scales:
        what = ("half-sample variances: BA re-run on halves of the tuple's tracks" if ba_source == "half_sample"
                else "unit-noise Schur-complement estimate")
        unit = "" if ba_source == "half_sample" else " px^2"
        lines += [f"Refined edges with bundle adjustment's covariance ({what}, "
                  "times the val split's scales " + ", ".join(f"{k} {v:.3g}" for k, v in ba_scales.items())
                  + f"{unit}): " + ", ".join(f"{s} {r['all'].get('n_ba', 0)} of {r['all']['n']}" for s, r in res.items())
                  + " trusted edges; the others use the learned model."]
    lines += [""]
    lines += covariance_report_lines(res)
    if learned_only:
        lines += ["", "### The learned part alone (no BA covariance), the same edges", ""]
        lines += covariance_report_lines(learned_only, heading=False)
    lines += ["", "## Plots", ""] + [f"![{k}]({p.name})" for k, p in plots.items()]
    write_markdown(paths["report"], lines)
    return paths | plots


def write_fusion_report(out_dir: str | Path, res: Mapping[str, Any], title: str, command: str = "", *,
                        streams: int, frames: int | str, val_streams: int) -> list[str]:
    """``report.md``, ``metrics.json`` and ``fusion_trajectories.png`` (the full route's fused trajectories
    of every test stream, aligned onto ground truth) of the ATE comparison (``res``: per route, sfm /
    full); returns the lines."""
    paths = report_folder(out_dir, "fusion_trajectories")
    write_metrics(paths["metrics"], {m: public(r) for m, r in res.items()}, private=True, default=float)
    lines = report_header(title, command)
    lines += [f"{streams} test streams of {frames} frames (windows of 5, stride 2, the last one ending at the last "
              "frame; trusted edges only, "
              + ("the lowest-u estimate of each pair (`--one-per-pair`)"
                 if res["full"].get("one_per_pair") else "every tuple's estimate of a pair")
              + ("; GeoCond's GNC thresholds per edge from its failure probability (`--gnc-prior`)"
                 if res["full"].get("gnc_prior") else "") + "), "
              f"equal-coverage scales from {val_streams} validation streams. ATE: RMSE of camera centres after "
              "Umeyama Sim(3) alignment, ground-truth units.", "",
              "| route | " + " | ".join(f"{s} median ATE" for s in SETTINGS) + " | GeoCond / best baseline |",
              "|---|" + "---|" * (len(SETTINGS) + 1)]
    for m, r in res.items():
        best = min(r["median_ate"]["fixed"], r["median_ate"]["inliers"])
        lines.append(f"| {m} ({r['robust']}) | " + " | ".join(f"{r['median_ate'][s]:.4f}" for s in SETTINGS)
                     + f" | {r['median_ate']['geocond'] / best:.2f} |")
    lines += ["", "Per stream (full route; ATE, and the median fused-rotation NEES in brackets):", "",
              "| stream | edges | " + " | ".join(SETTINGS) + " |", "|---|---|" + "---|" * len(SETTINGS)]
    for row in res["full"]["streams"]:
        lines.append(f"| {row.get('name', row['stream'])} | {row['n_edges']} | "
                     + " | ".join(f"{row[s]:.4f} ({row.get(f'{s}_rotation_nees', float('nan')):.2f})" for s in SETTINGS)
                     + " |")
    fn = res["full"].get("fused_rotation_nees")
    if fn:
        how = ("each tuple's edges counted once (their covariances times E / (n - 1), "
               "`control.fusion.tuple_inflation`)" if res["full"].get("tuple_correlation", True)
               else "every edge taken as independent (`--independent-edges`)")
        lines += ["", "Fused poses' covariances (full route, " + how + "): NEES of every test stream's fused "
                  "rotations but the gauge frame under their marginal (rotation block of `pose_covariance`), "
                  "chi2(3) median 2.37; the marginals of a stream whose edges fail the global test scaled by its "
                  "variance factor (`control.fusion_marginals.variance_factor`), and before that:", "",
                  "| setting | frames | NEES median | 95 % coverage | streams scaled | without the global test |",
                  "|---|---|---|---|---|---|"]
        for s in SETTINGS:
            w = fn[s].get("without_global_test")
            lines.append(f"| {s} | {fn[s]['n']} | {fn[s]['median']:.2f} | {fn[s]['coverage95']:.3f} | "
                         f"{fn[s].get('streams_scaled', 0)} | " +
                         (f"{w['median']:.2f} / {w['coverage95']:.3f} |" if w else "- |"))
    if res["full"].get("_trajectories"):
        trajectory_figure(paths["fusion_trajectories"], res["full"])
        lines += ["", "![fused trajectories](fusion_trajectories.png)"]
    write_markdown(paths["report"], lines)
    return lines


#: colours of the ATE comparison's settings in the trajectory figure
_COLOURS = {"fixed": "tab:orange", "inliers": "tab:green", "geocond": "tab:blue"}


def trajectory_figure(path: Path, route: Mapping[str, Any]) -> None:
    """One panel per test stream: ground-truth camera centres and each setting's fused centres after the
    Sim(3) alignment, seen along the ground truth's least principal axis (its two main axes drawn)."""
    import numpy as np

    plt = pyplot()
    trajs, rows = route["_trajectories"], route["streams"]
    cols = min(3, len(trajs))
    nrows = -(-len(trajs) // cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(3.6 * cols, 3.3 * nrows), squeeze=False)
    for ax in axes.ravel()[len(trajs):]:
        ax.axis("off")
    for ax, traj, row in zip(axes.ravel(), trajs, rows):
        gt = traj["gt"]
        mean = gt.mean(0)
        axes2 = np.linalg.svd(gt - mean, full_matrices=False)[2][:2]
        ax.plot(*((gt - mean) @ axes2.T).T, "k-o", ms=3, lw=1.5, label="ground truth")
        for s in SETTINGS:
            if s in traj:
                ax.plot(*((traj[s] - mean) @ axes2.T).T, "-", marker=".", color=_COLOURS[s], lw=1,
                        label=f"{s} (ATE {row[s]:.3g})")
        ax.set_title(str(row.get("name", f"stream {row['stream']}")), fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(fontsize=6)
    save_figure(fig, path)
