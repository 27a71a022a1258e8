#!/usr/bin/env python
"""Which trusted gross edges does the fusion's GNC keep, with and without thresholds from the failure probability? (issue 18)

    python scripts/gnc_prior_probe.py --model geocond_core/models/geocond_general.pt --refine

The rendered outdoor streams of ``geocond covariance fusion`` (test seeds SEED .., validation SEED+1000 ..,
classical-silent backbone), fused on the full route with GeoCond's covariances at equal coverage, once with
GNC's one threshold and once with one per edge from its ``p_fail``
(:func:`geocond_core.control.gnc.inlier_thresholds`, the ``--gnc-prior`` of the fusion command). Prints a JSON
line per test stream: trusted edges, the gross ones among them (rotation off by more than 2 deg or direction
by more than 10 deg), the median ``p_fail`` of the gross and of the other trusted edges, and how many of each
GNC kept (weight >= 0.5) without and with the prior. Nothing is written.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", type=Path, required=True, help="head checkpoint (its .cov.json beside it)")
    ap.add_argument("--refine", action="store_true", help="refine the tuples as the predictor does")
    ap.add_argument("--streams", type=int, default=6)
    ap.add_argument("--val-streams", type=int, default=3)
    ap.add_argument("--seed", type=int, default=500)
    args = ap.parse_args()

    from geocond_core.control.covariance import error_vectors, load_head_and_covariance
    from geocond_core.control.decisions import KEEP, REFINE
    from geocond_core.control.fusion import GNC_CHI2, fuse
    from geocond_core.control.gnc import inlier_thresholds
    from geocond_core.experiments.fusion import coverage_scale, relative_length_std, setting_covariances, stream_edges
    from geocond_core.geometry import relative_pose

    head, cov_model = load_head_and_covariance(args.model)

    def edges(seed: int) -> dict:
        return stream_edges("outdoor", seed, head, cov_model, refine=args.refine)

    val = [edges(args.seed + 1000 + k) for k in range(args.val_streams)]
    scale, scale_std = coverage_scale(val, "geocond"), relative_length_std(val)
    for k in range(args.streams):
        e = edges(args.seed + k)
        m = (e["decision"] == KEEP) | (e["decision"] == REFINE)
        g = e["gt_cam_from_world"]
        phi, delta = error_vectors(e["T"], relative_pose(g[e["frame_ids"][:, 0]], g[e["frame_ids"][:, 1]]))
        gross = ((np.degrees(np.linalg.norm(phi, axis=1)) > 2.0) | (np.degrees(np.linalg.norm(delta, axis=1)) > 10.0))[m]
        cov, w = setting_covariances(e, "geocond", scale_std)
        line = {"stream": args.seed + k, "trusted": int(m.sum()), "gross": int(gross.sum()),
                "p_fail_gross": float(np.median(e["p_fail"][m][gross])) if gross.any() else None,
                "p_fail_other": float(np.median(e["p_fail"][m][~gross]))}
        for name, thr in (("kept_without_prior", None), ("kept_with_prior", inlier_thresholds(e["p_fail"][m], GNC_CHI2))):
            r = fuse(e["frame_ids"][m], e["T"][m], e["tuple_id"][m], w[m], cov[m] * scale, mode="full", robust="gnc",
                     gnc_thresholds=thr)
            kept = r.gnc_weight >= 0.5
            line[name] = {"gross": int((kept & gross).sum()), "other": int((kept & ~gross).sum())}
        print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
