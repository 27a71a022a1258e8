#!/usr/bin/env python
"""Does the disagreement between tuples that re-estimate the same pair reveal the covariance misfit? (issue 18)

    python scripts/repeated_pair_probe.py build/tables/real-tuples5 --model geocond_core/models/geocond_real.pt

BA's covariance (times the file's ``ba_scales``) has the right median on the real val scene but is
about 10 x overconfident on entry-P10 and a little under-confident on Herz-Jesus-P8: a per-scene
misfit that BA's own residual does not reveal (``scripts/ba_residual_probe.py``). A stream of
overlapping tuples estimates many pairs ``(i, j)`` more than once, and the difference ``xi_ab`` of
two such estimates (no ground truth needed) has, were both estimates independent and their
covariances right, NEES ``xi_ab^T (S_a + S_b)^-1 xi_ab ~ chi2`` (variance-component estimation
from redundancy, Foerstner 1979). For each scene of the val and test splits this prints, as JSON
lines, over the trusted refined pairs of every tuple, the repeated pairs' factor
``F = median(NEES_ab) / chi2 median`` per block (rotation 3 dof, direction 2 dof, unit-noise BA
variances) and the NEES median / 95 % coverage against ground truth, then one line per split and
block of what a scene-adaptive covariance ``kappa * F_scene * ba_var`` would give
(``kappa`` fitted on the val split by the model's 50 / 95 % rule; tuples share images, so the
estimates are correlated and ``F`` alone is too small): ``all`` uses every repeat of the scene
(an upper bound), ``causal`` only those among tuples up to the current one (what a stream could
do), falling back to the file's static covariance with fewer than ``--min-repeats`` repeats.
Tables without repeated pairs (the rendered cov-16 has none among its trusted edges) print no factor.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from itertools import combinations
from pathlib import Path

import numpy as np


def repeat_pairs(rows: np.ndarray, frame_i: np.ndarray, frame_j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs ``(a, b)`` of ``rows`` (table row indices) that estimate the same frame pair."""
    groups: dict[tuple[int, int], list[int]] = defaultdict(list)
    for q in rows:
        groups[(int(frame_i[q]), int(frame_j[q]))].append(int(q))
    ab = np.array([ab for g in groups.values() for ab in combinations(g, 2)], np.int64).reshape(-1, 2)
    return ab[:, 0], ab[:, 1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("table", type=Path, help="pair table with psi_gt and ba_var (e.g. build/tables/real-tuples5)")
    ap.add_argument("--model", type=Path, required=True, help="head checkpoint (its .cov.json beside it)")
    ap.add_argument("--covariance", type=Path, default=None, help="covariance model (default: <model>.cov.json)")
    ap.add_argument("--min-repeats", type=int, default=5, help="repeated pairs a scene factor needs")
    args = ap.parse_args()

    from scipy.stats import chi2

    from geocond_core.control import covariance as cov
    from geocond_core.control import covariance_fit as cfit
    from geocond_core.pairtable import load_table

    head, model = cov.load_head_and_covariance(args.model, args.covariance)
    table = load_table(args.table)
    blocks = list(cov.BLOCKS.items())
    data = {}
    for split in ("val", "test"):
        t = table.split(split)
        te, e, static, uses_ba = cfit.published_variances(t, head, model)
        use = te["trusted"] & uses_ba
        scene, tup = np.asarray(t["scene"]), np.asarray(t["tuple_index"])
        fi, fj, psi = np.asarray(t["frame_i"]), np.asarray(t["frame_j"]), np.asarray(t["psi_ba"])
        ba = te["ba_var"]
        factor = {mode: np.full((len(t), len(blocks)), np.nan) for mode in ("all", "causal")}

        def factors(pool: np.ndarray) -> np.ndarray | None:
            a, b = repeat_pairs(pool, fi, fj)
            if len(a) < args.min_repeats:
                return None
            phi, delta = cov.error_vectors(psi[a], psi[b])
            d = np.column_stack([phi, delta])
            return np.array([np.median(cov.nees(d[:, list(c)], ba[a][:, list(c)] + ba[b][:, list(c)]))
                             / cov.CHI2_MEDIAN[name] for name, c in blocks])

        for s in sorted(set(scene[use].tolist())):
            rows = np.flatnonzero(use & (scene == s))
            f_all = factors(rows)
            line = {"split": split, "scene": s, "trusted_refined": int(len(rows)),
                    "repeated_pairs": int(len(repeat_pairs(rows, fi, fj)[0]))}
            if f_all is not None:
                factor["all"][rows] = f_all
            for q in rows:
                f = factors(rows[tup[rows] <= tup[q]])
                if f is not None:
                    factor["causal"][q] = f
            for k, (name, c) in enumerate(blocks):
                n = cov.nees(e[rows][:, list(c)], static[rows][:, list(c)])
                line[name] = {"repeat_factor": None if f_all is None else round(float(f_all[k]), 3),
                              "nees_median": round(float(np.median(n)), 3),
                              "coverage95": round(float(np.mean(n <= chi2.ppf(0.95, len(c)))), 3)}
            print(json.dumps(line), flush=True)
        data[split] = (e, static, ba, use, factor)

    for mode in ("all", "causal"):
        e_v, _, ba_v, use_v, f_v = data["val"]
        for k, (name, c) in enumerate(blocks):
            cols = list(c)
            fit = use_v & np.isfinite(f_v[mode][:, k])
            if fit.sum() < 5:
                print(json.dumps({"mode": mode, "block": name, "adaptive": "too few val rows with a factor"}))
                continue
            kappa = cfit.calibration_scale(cov.nees(e_v[fit][:, cols], ba_v[fit][:, cols] * f_v[mode][fit, k, None]),
                                          len(cols))
            for split, (e, static, ba, use, f) in data.items():
                var = static[:, cols].copy()
                have = use & np.isfinite(f[mode][:, k])
                var[have] = ba[have][:, cols] * kappa * f[mode][have, k, None]
                n0, n = cov.nees(e[use][:, cols], static[use][:, cols]), cov.nees(e[use][:, cols], var[use])
                q = chi2.ppf(0.95, len(cols))
                print(json.dumps({"mode": mode, "block": name, "split": split, "kappa": round(float(kappa), 3),
                                  "rows": int(use.sum()), "with_factor": int(have.sum()),
                                  "static": {"nees_median": round(float(np.median(n0)), 3),
                                             "coverage95": round(float(np.mean(n0 <= q)), 3)},
                                  "adaptive": {"nees_median": round(float(np.median(n)), 3),
                                               "coverage95": round(float(np.mean(n <= q)), 3)}}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
