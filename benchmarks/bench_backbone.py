"""Benchmark of the classical backbone: wall time per 5-frame 320 x 240 tuple.

Prints one JSON object. Tuples are rendered once (untimed) with :mod:`geocond_core.data.synth`
(indoor / object / outdoor, forward and orbit trajectories); each tuple is run ``--runs`` times
after one warm-up call and the per-tuple median is taken; the reported median / p90 are over
tuples. Stage times (SIFT extraction, matching + two-view geometry of all 10 pairs,
triangulation + PnP registration) are medians over tuples. A second figure is the cost of one
extra pass that reuses features and matches (what each orbit-variance permutation costs).

Usage: ``python benchmarks/bench_backbone.py [--runs 3] [--seeds 2]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from geocond_core.backbones.classical import ClassicalBackbone  # noqa: E402
from geocond_core.data.synth import render_scene  # noqa: E402
from geocond_core.learn.features import all_pairs  # noqa: E402
from geocond_core.learn.teachers import gt_pose_error  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--seeds", type=int, default=2)
    args = ap.parse_args()
    S = 5
    t0 = time.perf_counter()
    seqs = [render_scene(f, S, tj, s) for f in ("indoor", "object", "outdoor") for tj in ("forward", "orbit")
            for s in range(args.seeds)]
    render_s = time.perf_counter() - t0
    bb = ClassicalBackbone()
    bb(list(seqs[0].images), seqs[0].K)  # warm-up (extractor creation)
    totals, stages, reuse, errs = [], {"features": [], "two_view": [], "reconstruct": []}, [], []
    for seq in seqs:
        imgs = list(seq.images)
        ts, last = [], None
        for _ in range(args.runs):
            t = time.perf_counter()
            last = bb.run(imgs, seq.K)
            ts.append(time.perf_counter() - t)
        totals.append(statistics.median(ts) * 1e3)
        for k in stages:
            stages[k].append(last.timings[k] * 1e3)
        m = {(i, j): last.two_view[(i, j)].matches for i, j in all_pairs(S).tolist()}
        t = time.perf_counter()
        bb.run(imgs, seq.K, features=last.features, matches=m)
        reuse.append((time.perf_counter() - t) * 1e3)
        errs.append(np.median(gt_pose_error(last.prediction, seq.cam_from_world)))
    out = {
        "benchmark": "backbone_per_tuple",
        "backbone": bb.name,
        "frames": S,
        "image_hw": list(seqs[0].images.shape[1:3]),
        "tuples": len(seqs),
        "runs_per_tuple": args.runs,
        "median_ms": round(statistics.median(totals), 1),
        "p90_ms": round(float(np.percentile(totals, 90)), 1),
        "stage_median_ms": {k: round(statistics.median(v), 1) for k, v in stages.items()},
        "reuse_features_and_matches_median_ms": round(statistics.median(reuse), 1),
        "median_pose_error_deg": round(float(np.median(errs)), 3),
        "render_s": round(render_s, 2),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "cpu_count": os.cpu_count(),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
