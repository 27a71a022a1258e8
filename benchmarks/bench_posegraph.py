"""Benchmark of weighted rotation averaging: solve time versus graph size for every solver.

Prints one JSON object. Target (issue 7) on the 2-core CPU: ``chordal_lm`` median <= 50 ms for
200 nodes / 2000 edges; ``shonan`` and ``gnc_tls`` are reported as measured. Each graph is a
seeded random connected graph (random tree plus uniform extra edges) over random
rotations; edges carry 3 deg rms rotation noise, weights are drawn uniformly in [0.2, 1], and
two scenarios are timed: ``inliers`` (noise only) and ``outliers`` (5 % of the edges replaced by
90-180 deg errors, which costs LM more iterations). Times are wall times of the whole
``average_rotations`` call (validation, re-indexing, chordal initialisation, gtsam solve,
residuals); the median over ``--runs`` timed runs after one warm-up run.

Usage: ``python benchmarks/bench_posegraph.py [--runs 7] [--sizes 50:250,100:500,200:2000,500:5000]``

Runs in about a minute on 2 cores (the 500 / 5000 GNC case dominates).
"""

from __future__ import annotations

import argparse
import importlib.metadata
import itertools
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from geocond_core import geometry as g  # noqa: E402
from geocond_core.control import posegraph as pg  # noqa: E402
from geocond_core.evaluation import rotation_errors as re_  # noqa: E402

TARGET_MS = 50.0
TARGET_SIZE = (200, 2000)
SCENARIOS = {"inliers": 0.0, "outliers": 0.05}  # fraction of 90-180 deg outlier edges


def random_problem(N: int, P: int, seed: int = 0, noise_deg: float = 3.0, outlier_frac: float = 0.05):
    """Edges ``(P, 2)``, noisy ``R_ij = R_j R_i^T`` ``(P, 3, 3)``, weights ``(P,)``, GT camera-from-world."""
    if not N - 1 <= P <= N * (N - 1) // 2:
        raise ValueError(f"sizes: {P} edges impossible for a connected simple graph on {N} nodes")
    rng = np.random.default_rng(seed)
    R_cw = g.so3_exp(rng.normal(size=(N, 3)) * 2.0)
    pairs = {(int(rng.integers(k)), k) for k in range(1, N)}
    while len(pairs) < P:
        a, b = sorted(rng.choice(N, 2, replace=False).tolist())
        pairs.add((a, b))
    e = np.array(sorted(pairs), dtype=np.int64)
    R_rel = R_cw[e[:, 1]] @ np.swapaxes(R_cw[e[:, 0]], -1, -2)
    rv = rng.normal(size=(P, 3)) * np.radians(noise_deg) / np.sqrt(3)
    out = rng.random(P) < outlier_frac
    axis = rng.normal(size=(int(out.sum()), 3))
    rv[out] = axis / np.linalg.norm(axis, axis=1, keepdims=True) * np.radians(rng.uniform(90, 180, out.sum()))[:, None]
    noisy = g.so3_exp(rv) @ R_rel
    w = rng.uniform(0.2, 1.0, P)
    return e, noisy, w, R_cw, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7, help="timed runs per case (median reported, >= 5)")
    ap.add_argument("--sizes", default="50:250,100:500,200:2000,500:5000", help="N:P,N:P,... graph sizes")
    args = ap.parse_args()
    runs = max(5, args.runs)
    sizes = [tuple(int(x) for x in s.split(":")) for s in args.sizes.split(",")]
    if TARGET_SIZE not in sizes:
        sizes.append(TARGET_SIZE)

    load_before = os.getloadavg()[0]
    cases = []
    for (N, P), (scenario, frac) in itertools.product(sizes, SCENARIOS.items()):
        e, R_rel, w, R_cw, out = random_problem(N, P, outlier_frac=frac)
        for solver in pg.SOLVERS:
            res = pg.average_rotations(e, R_rel, w, solver=solver)  # warm-up
            times, inner = [], []
            for _ in range(runs):
                t0 = time.perf_counter()
                res = pg.average_rotations(e, R_rel, w, solver=solver)
                times.append((time.perf_counter() - t0) * 1e3)
                inner.append(res.solve_time_s * 1e3)
            err = re_.global_rotation_error_deg(res.rotations_cw, R_cw, frame="camera_from_world")
            case = {
                "scenario": scenario,
                "nodes": N,
                "edges": P,
                "solver": solver,
                "median_ms": round(statistics.median(times), 2),
                "min_ms": round(min(times), 2),
                "max_ms": round(max(times), 2),
                "median_solve_time_ms": round(statistics.median(inner), 2),
                "median_global_rot_err_deg": round(float(np.median(err)), 3),
                "max_global_rot_err_deg": round(float(err.max()), 3),
                "outlier_edges": int(out.sum()),
            }
            if solver == "gnc_tls":
                case["rejected_edges"] = int(res.rejected.sum())
                case["rejected_true_outliers"] = int((res.rejected & out).sum())
            if solver == "shonan":
                case["certified"] = res.certified
            cases.append(case)

    tgt = {
        c["scenario"]: c["median_ms"]
        for c in cases
        if (c["nodes"], c["edges"]) == TARGET_SIZE and c["solver"] == "chordal_lm"
    }
    result = {
        "benchmark": "posegraph_solve_time",
        "runs": runs,
        "noise_deg": 3.0,
        "scenarios": SCENARIOS,
        "target": {
            "solver": "chordal_lm", "nodes": TARGET_SIZE[0], "edges": TARGET_SIZE[1], "max_median_ms": TARGET_MS
        },
        "target_median_ms": tgt,
        "meets_time_target": {k: v <= TARGET_MS for k, v in tgt.items()},
        "cases": cases,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "gtsam": importlib.metadata.version("gtsam"),
        "cpu_count": os.cpu_count(),
        # the machine is shared: a 1-min load average above ~1 means other jobs competed for the cores
        "loadavg_1min_before_after": [round(load_before, 2), round(os.getloadavg()[0], 2)],
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
