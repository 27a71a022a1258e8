#!/usr/bin/env python
"""How far can any per-scene rescaling of BA's covariance take the coverage on real photos? (issue 18)

    python scripts/scene_scale_ceiling.py build/tables/real-tuples5 --model geocond_core/models/geocond_real.pt

BA's covariance of a refined edge (times the covariance file's ``ba_scales``) is right on one real
scene and 10-25 x too small on others (``scripts/repeated_pair_probe.py``), so an online
self-calibration would estimate one factor per scene. This prints its ceiling: per split and
block, each scene's trusted BA-covariance edges rescaled *with ground truth* so that their NEES
median is the chi2 median (and, second, 1.5, the lowest median the issue's target allows), and the
95 % coverage of the pooled result; plus each scene's own NEES median, coverage and the ratio of its
95 % quantile to its median against chi2's (1: a Gaussian shape; larger: heavier tails, which no
scene factor covers). An oracle, not a model: nothing is fitted or written.

Also per scene the median error of those edges (degrees: the norm of the block's error vector), their
median ``inlier_ratio`` (the two-view RANSAC inlier fraction, known without ground truth) and the Spearman
correlation of NEES and inlier ratio within the scene; the last line, per block, the Spearman correlation
over all scenes of their NEES median and median inlier ratio (a candidate for what a per-scene factor could
be read from), and what that factor would reach where it was not fitted: leave one place out (a place: the
scene name without a trailing ``-P<number>``, Strecha's naming), the log NEES median of the other places'
scenes fitted as a line in the median inlier ratio, each held-out scene rescaled so that its predicted median
is chi2's, and the 95 % coverage and NEES median of the test split and of all scenes so rescaled.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("table", type=Path, help="pair table with psi_gt and ba_var (e.g. build/tables/real-tuples5)")
    ap.add_argument("--model", type=Path, required=True, help="head checkpoint (its .cov.json beside it)")
    ap.add_argument("--covariance", type=Path, default=None, help="covariance model (default: <model>.cov.json)")
    args = ap.parse_args()

    from scipy.stats import chi2, spearmanr

    from geocond_core.control import covariance as cov
    from geocond_core.control import covariance_fit as cfit
    from geocond_core.pairtable import load_table

    head, model = cov.load_head_and_covariance(args.model, args.covariance)
    table = load_table(args.table)
    # per block, per scene: its edges' NEES, their inlier ratios and the scene's split
    per_scene: dict[str, dict[str, tuple[np.ndarray, np.ndarray, str]]] = {name: {} for name in cov.BLOCKS}
    for split in ("train", "val", "test"):
        t = table.split(split)
        te, e, v, uses_ba = cfit.published_variances(t, head, model)
        use = te["trusted"] & uses_ba
        scene = np.asarray(t["scene"])[use]
        inlier = np.asarray(t["inlier_ratio"], np.float64)[use]
        for name, cols in cov.BLOCKS.items():
            c, dof = list(cols), len(cols)
            n = cov.nees(e[use][:, c], v[use][:, c])
            ok = np.isfinite(n)  # pure rotations have no direction (rendered tables)
            err = np.degrees(np.linalg.norm(e[use][:, c], axis=1))[ok]
            n, scene_b, inlier_b = n[ok], scene[ok], inlier[ok]
            q95 = chi2.ppf(0.95, dof)
            line = {"split": split, "block": name, "n": int(len(n)), "scenes": {}}
            for target, key in ((float(chi2.median(dof)), "coverage95_at_chi2_median"), (1.5, "coverage95_at_median_1.5")):
                pooled = np.concatenate([n[scene_b == s] * target / np.median(n[scene_b == s])
                                         for s in np.unique(scene_b)])
                line[key] = round(float(np.mean(pooled <= q95)), 3)
            for s in np.unique(scene_b):
                ns, inl, es = n[scene_b == s], inlier_b[scene_b == s], err[scene_b == s]
                line["scenes"][str(s)] = {
                    "n": int(len(ns)), "error_median_deg": round(float(np.median(es)), 3),
                    "nees_median": round(float(np.median(ns)), 2),
                    "coverage95": round(float(np.mean(ns <= q95)), 3),
                    "tail_ratio": round(float(np.quantile(ns, 0.95) / np.median(ns) / (q95 / chi2.median(dof))), 2),
                    "inlier_ratio_median": round(float(np.median(inl)), 3),
                    "spearman_nees_inlier_ratio": round(float(spearmanr(ns, inl).statistic), 2)}
                per_scene[name][str(s)] = (ns, inl, split)
            print(json.dumps(line), flush=True)
    for name, scenes in per_scene.items():
        med = np.array([np.median(ns) for ns, _, _ in scenes.values()])
        inl = np.array([np.median(i) for _, i, _ in scenes.values()])
        dof = len(cov.BLOCKS[name])
        place = np.array([re.sub(r"-P\d+$", "", s) for s in scenes])
        rescaled, predicted = [], {}
        for k, (s, (ns, _, split)) in enumerate(scenes.items()):
            other = place != place[k]
            slope, icept = np.polyfit(inl[other], np.log(med[other]), 1)
            predicted[s] = float(np.exp(icept + slope * inl[k]))
            rescaled.append((ns * chi2.median(dof) / predicted[s], split))
        test = np.concatenate([r for r, split in rescaled if split == "test"] or [np.zeros(0)])
        every = np.concatenate([r for r, _ in rescaled])
        q95 = chi2.ppf(0.95, dof)
        print(json.dumps({"block": name, "scenes": len(scenes),
                          "spearman_over_scenes_nees_median_inlier_ratio_median":
                              round(float(spearmanr(med, inl).statistic), 2),
                          "leave_one_place_out_inlier_factor": {
                              "test_coverage95": round(float(np.mean(test <= q95)), 3),
                              "test_nees_median": round(float(np.median(test)), 2) if test.size else None,
                              "all_coverage95": round(float(np.mean(every <= q95)), 3),
                              "predicted_nees_median": {k: round(p, 2) for k, p in predicted.items()}}}),
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
