#!/usr/bin/env python
"""How many tuples does bundle adjustment collapse on, and what does the Cauchy retry give? (issue 18)

    python scripts/ba_collapse_probe.py            # the rendered table cov-16's 192 tuples (about 7 min)

Renders the scenes of ``geocond dataset build --family indoor --family object --family outdoor --scenes 16
--seed 1`` (cov-16) and runs the classical backbone and :func:`geocond_core.control.refine.bundle_adjust` on
each tuple twice: with the Huber loss alone (``retry_loss=None``, ``max_removed_fraction=1``: every pass
runs, nothing is refused) and as shipped (a collapse starts again with the Cauchy loss). Prints a JSON line
per tuple whose Huber passes deleted more than ``--report-fraction`` of its points (fraction deleted, median
translation-direction error against ground truth of the feed-forward, Huber and shipped poses, whether the
shipped BA succeeded and its message), then one summary line: tuples, collapses (more than half deleted),
and the largest fraction among the other tuples.
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--report-fraction", type=float, default=0.5)
    args = ap.parse_args()

    from geocond_core.backbones import make_backbone
    from geocond_core.control.covariance import error_vectors
    from geocond_core.control.refine import bundle_adjust
    from geocond_core.data.synth import render_scene
    from geocond_core.data.table_builder import BuildConfig, plan_scenes, tuple_windows
    from geocond_core.geometry import relative_poses
    from geocond_core.learn.features import all_pairs

    cfg = BuildConfig(families=("indoor", "object", "outdoor"), scenes=16, seed=1)
    backbone = make_backbone("classical")
    fractions = []
    for plan in plan_scenes(cfg):
        seq = render_scene(plan.family, cfg.frames_per_scene, cfg.trajectory, plan.seed, cfg.width, cfg.height)
        for k, window in enumerate(tuple_windows(len(seq), cfg.tuple_size, cfg.tuples_per_scene)):
            w = np.asarray(window)
            res = backbone.run(list(seq.images[w]), seq.K[w], w)
            huber = bundle_adjust(res, retry_loss=None, max_removed_fraction=1.0)
            if not huber.success:
                continue
            frac = huber.num_removed_points / max(huber.num_points + huber.num_removed_points, 1)
            fractions.append(frac)
            if frac <= args.report_fraction:
                continue
            shipped = bundle_adjust(res)
            pairs = all_pairs(len(w))
            T_gt = relative_poses(seq.cam_from_world[w], pairs)

            def direction_deg(E: np.ndarray) -> float:
                d = error_vectors(relative_poses(E, pairs), T_gt)[1]
                return round(float(np.median(np.degrees(np.linalg.norm(d, axis=1)))), 1)

            print(json.dumps({"scene": plan.scene, "split": plan.split, "tuple": k, "removed_fraction": round(frac, 3),
                              "direction_deg_median": {"feed_forward": direction_deg(res.prediction.extrinsics),
                                                       "huber": direction_deg(huber.extrinsics),
                                                       "shipped": direction_deg(shipped.extrinsics)},
                              "shipped_success": shipped.success, "shipped_message": shipped.message}), flush=True)
    f = np.asarray(fractions)
    print(json.dumps({"tuples_adjusted": int(len(f)), "collapsed": int((f > 0.5).sum()),
                      "largest_other_fraction": round(float(f[f <= 0.5].max()), 3) if (f <= 0.5).any() else None}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
