#!/usr/bin/env python
"""Does the feed-forward / bundle-adjusted disagreement of a refined edge reveal BA's covariance misfit? (issue 18)

    python scripts/ba_disagreement_probe.py build/tables/real-tuples5 --model geocond_core/models/geocond_real.pt
    python scripts/ba_disagreement_probe.py build/tables/cov-16 --model geocond_core/models/geocond_general.pt

A refined edge carries two estimates of its pose, the backbone's and BA's; their difference
``d = Log(T_ba^-1 T_ff)`` (rotation / direction blocks, :func:`geocond_core.control.covariance.error_vectors`)
costs nothing at run time. This fits, per block on the val split's trusted BA-covariance edges, the
variance ``k1 * ba_var + k2 * |d_block|^2 / dof`` by maximum likelihood (Gaussian NLL of the
ground-truth error; ``k2 = 0``: BA's covariance alone), then the covariance file's 50 / 95 % scale
(:func:`~geocond_core.control.covariance_fit.calibration_scale`), and prints, as JSON lines, the NEES median
and 95 % coverage of the trusted edges per split (the other trusted edges keep the file's
covariance). No fitted value is written anywhere: an exploration of a lead, not a model.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("table", type=Path, help="pair table with psi_gt and ba_var")
    ap.add_argument("--model", type=Path, required=True, help="head checkpoint (its .cov.json beside it)")
    ap.add_argument("--covariance", type=Path, default=None, help="covariance model (default: <model>.cov.json)")
    args = ap.parse_args()

    from scipy.optimize import minimize
    from scipy.stats import chi2

    from geocond_core.control import covariance as cov
    from geocond_core.control import covariance_fit as cfit
    from geocond_core.pairtable import load_table

    head, model = cov.load_head_and_covariance(args.model, args.covariance)
    table = load_table(args.table)
    data = {}
    for split in ("train", "val", "test"):
        t = table.split(split)
        te, e, static, uses_ba = cfit.published_variances(t, head, model)
        phi, delta = cov.error_vectors(t["psi_ba"], t["psi"])
        data[split] = {"e": e, "static": static, "ba": te["ba_var"], "use_ba": te["trusted"] & uses_ba,
                       "trusted": te["trusted"], "d": np.column_stack([phi, delta])}
    for name, cols in cov.BLOCKS.items():
        c, dof = list(cols), len(cols)

        def variances(D: dict, k1: float, k2: float) -> np.ndarray:
            v, r = D["static"][:, c].copy(), D["use_ba"]
            v[r] = k1 * D["ba"][r][:, c] + k2 * (D["d"][r][:, c] ** 2).sum(1, keepdims=True) / dof
            return v

        V = data["val"]
        m = V["use_ba"] & np.isfinite(V["e"][:, c]).all(1)  # (pure rotations have no direction)

        def nll(p: np.ndarray) -> float:
            v = variances(V, float(np.exp(p[0])), float(np.exp(p[1])))[m]
            return float(np.sum(0.5 * (V["e"][m][:, c] ** 2 / v + np.log(v))))

        alone = minimize(lambda p: nll(np.array([p[0], -700.0])), [0.0], method="Nelder-Mead").x[0]
        both = minimize(nll, [alone, -3.0], method="Nelder-Mead").x
        for label, (k1, k2) in (("ba", (float(np.exp(alone)), 0.0)), ("ba+disagreement", tuple(np.exp(both)))):
            s = cfit.calibration_scale(cov.nees(V["e"][m][:, c], variances(V, k1, k2)[m]), dof)
            line = {"block": name, "variance": label, "k1": round(k1 * s, 4), "k2": round(k2 * s, 4)}
            for split, D in data.items():
                keep = D["trusted"] & np.isfinite(D["e"][:, c]).all(1)
                n = cov.nees(D["e"][keep][:, c], variances(D, k1 * s, k2 * s)[keep])
                line[split] = {"n": int(keep.sum()), "nees_median": round(float(np.median(n)), 2),
                               "coverage95": round(float(np.mean(n <= chi2.ppf(0.95, dof))), 3)}
            print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
