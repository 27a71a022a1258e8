"""Benchmark of the light bundle adjustment (REFINE action): wall time per 5-frame tuple.

Prints one JSON object. Target (issue 4) on the 2-core CPU: median <= 100 ms per tuple. The
tuples (320 x 240, rendered once, untimed) cover well-conditioned (forward, orbit) and
low-parallax (tiny_baseline) trajectories of the three scene families; the backbone runs once
per tuple (untimed) and :func:`geocond_core.control.refine.bundle_adjust` is timed ``--runs`` times
(median per tuple; median / p90 / max over tuples). Problem sizes and the reprojection error
before / after are reported alongside.

``--covariance [hessian|half_sample]`` times it with the variances of the refined poses the predictor asks
for when its covariance model has ``ba_scales`` (``ba_source``): BA's Hessian covariance (``hessian``, the
default of a bare ``--covariance``) or the half-sample variances
(:func:`geocond_core.control.half_samples.half_sample_variances`, BA first, then its half samples;
``--half-samples`` how many, default :data:`~geocond_core.control.half_samples.HALF_SAMPLES`).

Usage: ``python benchmarks/bench_refine.py [--runs 3] [--seeds 2] [--covariance [hessian|half_sample]]
[--half-samples N]``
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
from geocond_core.control.half_samples import HALF_SAMPLES, half_sample_variances  # noqa: E402
from geocond_core.control.refine import bundle_adjust  # noqa: E402
from geocond_core.learn.features import all_pairs  # noqa: E402
from geocond_core.data.synth import render_scene  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--covariance", nargs="?", const="hessian", default=None, choices=["hessian", "half_sample"],
                    help="also estimate the refined poses' variances (bare: hessian)")
    ap.add_argument("--half-samples", type=int, default=HALF_SAMPLES,
                    help=f"halves per tuple with --covariance half_sample (default {HALF_SAMPLES})")
    args = ap.parse_args()
    bb = ClassicalBackbone()
    results = []
    for fam in ("indoor", "object", "outdoor"):
        for tj in ("forward", "orbit", "tiny_baseline"):
            for s in range(args.seeds):
                seq = render_scene(fam, 5, tj, s)
                results.append((tj, bb.run(list(seq.images), seq.K)))
    halves = args.half_samples if args.covariance == "half_sample" else 0
    bundle_adjust(results[0][1])  # warm-up
    times, by_traj, obs, pts, ratio, passes = [], {}, [], [], [], []
    for tj, res in results:
        ts, ba = [], None
        for _ in range(args.runs):
            t = time.perf_counter()
            ba = bundle_adjust(res, covariance=args.covariance == "hessian",
                               half_samples=halves)
            if args.covariance == "half_sample":
                half_sample_variances(ba, all_pairs(len(res.features)))
            ts.append(time.perf_counter() - t)
        ms = statistics.median(ts) * 1e3
        times.append(ms)
        by_traj.setdefault(tj, []).append(ms)
        obs.append(ba.num_observations)
        pts.append(ba.num_points)
        passes.append(ba.num_removed_points)
        if ba.success:
            ratio.append(ba.reprojection_error_after / ba.reprojection_error_before)
    out = {
        "benchmark": "bundle_adjustment_per_tuple",
        "frames": 5,
        "tuples": len(results),
        "runs_per_tuple": args.runs,
        "covariance": args.covariance,
        "half_samples": halves,
        "median_ms": round(statistics.median(times), 1),
        "p90_ms": round(float(np.percentile(times, 90)), 1),
        "max_ms": round(max(times), 1),
        "median_ms_by_trajectory": {k: round(statistics.median(v), 1) for k, v in by_traj.items()},
        "target_ms": 100.0,
        "meets_time_target": statistics.median(times) <= 100.0,
        "median_observations": int(np.median(obs)),
        "median_points": int(np.median(pts)),
        "median_removed_points": int(np.median(passes)),
        "median_reprojection_ratio_after_over_before": round(float(np.median(ratio)), 4),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "cpu_count": os.cpu_count(),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
