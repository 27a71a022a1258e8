#!/usr/bin/env python
"""Does bundle adjustment announce the gross direction failures among the trusted edges? (issue 18)

    python scripts/refinement_shift_probe.py build/tables/cov-16 --model geocond_core/models/geocond_general.pt
    python scripts/refinement_shift_probe.py build/tables/real-tuples5 --model geocond_core/models/geocond_real.pt

A refined edge carries the backbone's pose and BA's. For the trusted REFINE edges of each split this
prints, as JSON lines, how many BA moved in translation direction by more than ``--max-shift-deg``
(angle between the two directions), how many of those are off by more than 10 deg in direction
after BA (of how many such trusted edges there are), and the direction block's NEES median / 95 %
coverage of the trusted edges with the covariance file's variances and with those edges' direction
published as unknown (1 rad^2 per tangent). Nothing is written: the lead of commit 3f0e5ea (reverted:
the refined rendered streams' fused ATE got worse with it, see README "Edge covariance").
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
    ap.add_argument("--max-shift-deg", type=float, default=10.0)
    args = ap.parse_args()

    from geocond_core.control import covariance as cov
    from geocond_core.control import covariance_fit as cfit
    from geocond_core.evaluation.covariance_consistency import consistency
    from geocond_core.pairtable import load_table

    head, model = cov.load_head_and_covariance(args.model, args.covariance)
    table = load_table(args.table)
    for split in ("train", "val", "test"):
        t = table.split(split)
        te, e, var, _ = cfit.published_variances(t, head, model)
        keep = te["trusted"]
        shift = np.degrees(np.linalg.norm(cov.error_vectors(t["psi_ba"], t["psi"])[1], axis=1))
        lost = keep & te["recommended_ba"] & (np.nan_to_num(shift) > args.max_shift_deg)
        gross = keep & (np.degrees(np.linalg.norm(e[:, 3:], axis=1)) > 10.0)
        unknown = var.copy()
        unknown[lost, 3:] = 1.0
        line = {"split": split, "trusted": int(keep.sum()), "moved": int(lost.sum()),
                "moved_gross": int((lost & gross).sum()), "gross": int(gross.sum())}
        for name, v in (("file", var), ("direction_unknown", unknown)):
            d = consistency(e[keep], v[keep])["direction"]
            line[name] = {"nees_median": round(d["nees_median"], 2), "coverage95": round(d["coverage95"], 3)}
        print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
