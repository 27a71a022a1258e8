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
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("table", type=Path, help="pair table with psi_gt and ba_var (e.g. build/tables/real-tuples5)")
    ap.add_argument("--model", type=Path, required=True, help="head checkpoint (its .cov.json beside it)")
    ap.add_argument("--covariance", type=Path, default=None, help="covariance model (default: <model>.cov.json)")
    args = ap.parse_args()

    from scipy.stats import chi2

    from geocond_core.control import covariance as cov
    from geocond_core.control import covariance_fit as cfit
    from geocond_core.pairtable import load_table

    head, model = cov.load_head_and_covariance(args.model, args.covariance)
    table = load_table(args.table)
    for split in ("train", "val", "test"):
        t = table.split(split)
        te, e, v, uses_ba = cfit.published_variances(t, head, model)
        use = te["trusted"] & uses_ba
        scene = np.asarray(t["scene"])[use]
        for name, cols in cov.BLOCKS.items():
            c, dof = list(cols), len(cols)
            n = cov.nees(e[use][:, c], v[use][:, c])
            ok = np.isfinite(n)  # pure rotations have no direction (rendered tables)
            n, scene_b = n[ok], scene[ok]
            q95 = chi2.ppf(0.95, dof)
            line = {"split": split, "block": name, "n": int(len(n)), "scenes": {}}
            for target, key in ((float(chi2.median(dof)), "coverage95_at_chi2_median"), (1.5, "coverage95_at_median_1.5")):
                pooled = np.concatenate([n[scene_b == s] * target / np.median(n[scene_b == s])
                                         for s in np.unique(scene_b)])
                line[key] = round(float(np.mean(pooled <= q95)), 3)
            for s in np.unique(scene_b):
                ns = n[scene_b == s]
                line["scenes"][str(s)] = {
                    "n": int(len(ns)), "nees_median": round(float(np.median(ns)), 2),
                    "coverage95": round(float(np.mean(ns <= q95)), 3),
                    "tail_ratio": round(float(np.quantile(ns, 0.95) / np.median(ns) / (q95 / chi2.median(dof))), 2)}
            print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
