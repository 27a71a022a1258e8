"""Benchmark of full-pose fusion (``geocond_core.control.fusion.fuse``): wall time and ATE versus graph size.

Prints one JSON object. What the pose_graph node runs in ``mode:=sfm`` / ``full`` on each edge array
(no issue names a target: reported as measured). Each problem is a camera path (a smooth random walk
of ``N`` frames looking ahead) cut into windows of 5 frames every 2, the last ending at the last frame
(the tuple streams of ``geocond covariance fusion``), every window's 10 relative poses in a random scale of its own, with
1 deg rotation and 1 % translation noise and, in the ``outliers`` scenario, 5 % of the edges replaced
by 90-180 deg rotation errors; covariances: one fixed sigma (0.05 rad / tuple units) for every edge.
Times are wall times of the whole ``fuse`` call (rotation averaging, MFAS, translation recovery from
its linear start, and for ``full`` the Pose3 graph with the tuple scales as variables, one joint solve (Gauss-Newton;
``--joint-solver lm``: Levenberg-Marquardt, as before); ``gnc``:
GNC-TLS, on the rotations too, then the joint solve on its inliers; full mode also computes the
newest frame's marginal covariance, as the node does); the median over
``--runs`` timed runs after one warm-up (none with ``--runs 1``). ATE: RMSE of the fused camera centres
after the Sim(3) alignment, in units of the path's mean step. The GNC route is timed up to
``--gnc-max`` frames only: it grows fastest (minutes per call at 1000 frames), which is what the
pose_graph node's ``window`` parameter is for.

Usage: ``python benchmarks/bench_fusion.py [--runs 3] [--sizes 50,200,500] [--gnc-max 200] [--joint-solver lm]``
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

from geocond_core.control.fusion import fixed_sigma_covariance, fuse  # noqa: E402
from geocond_core.experiments.fusion import window_starts  # noqa: E402
from geocond_core.geometry import camera_centers, look_at, relative_poses, so3_exp  # noqa: E402
from geocond_core.geometry.alignment import ate_sim3  # noqa: E402

SCENARIOS = {"inliers": 0.0, "outliers": 0.05}
ROUTES = (("sfm", "none"), ("full", "none"), ("full", "gnc"))


def path_problem(N: int, seed: int = 0, outlier_frac: float = 0.0, window: int = 5, stride: int = 2):
    """``(frame_ids (P,2), T (P,4,4), tuple_id (P,), gt camera-from-world (N,4,4), outlier mask (P,))``."""
    rng = np.random.default_rng(seed)
    heading = np.cumsum(rng.normal(0, 0.15, N))
    steps = np.column_stack([np.cos(heading), rng.normal(0, 0.1, N), np.sin(heading)])
    eyes = np.cumsum(steps, axis=0)
    ahead = eyes + 3.0 * steps + np.array([0.0, 0.2, 0.0])
    gt = np.array([look_at(e, a) for e, a in zip(eyes, ahead)])
    pairs = np.array([(a, b) for a in range(window) for b in range(a + 1, window)])
    fids, Ts, tids = [], [], []
    for k, s0 in enumerate(window_starts(N, window, stride)):
        w = np.arange(s0, s0 + window)
        Tr = relative_poses(gt[w], pairs)
        Tr[:, :3, :3] = Tr[:, :3, :3] @ so3_exp(rng.normal(0, np.radians(1.0) / np.sqrt(3), (len(Tr), 3)))
        Tr[:, :3, 3] = (Tr[:, :3, 3] * (1 + rng.normal(0, 0.01, (len(Tr), 3)))) * rng.uniform(0.3, 3.0)
        fids.append(w[pairs]), Ts.append(Tr), tids.append(np.full(len(Tr), k))
    f, T, tid = np.concatenate(fids), np.concatenate(Ts), np.concatenate(tids)
    out = rng.random(len(f)) < outlier_frac
    axis = rng.normal(size=(int(out.sum()), 3))
    T[out, :3, :3] = so3_exp(axis / np.linalg.norm(axis, axis=1, keepdims=True)
                             * np.radians(rng.uniform(90, 180, int(out.sum())))[:, None]) @ T[out, :3, :3]
    return f, T, tid, gt, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="timed runs per case (median reported)")
    ap.add_argument("--sizes", default="50,200,500", help="frames per path, comma-separated")
    ap.add_argument("--gnc-max", type=int, default=200, help="time the GNC route on paths up to this many frames")
    ap.add_argument("--joint-solver", default="gauss_newton", choices=["gauss_newton", "lm"],
                    help="optimiser of the full route's joint solve (lm: Levenberg-Marquardt, the route before)")
    args = ap.parse_args()
    runs = max(1, args.runs)
    sizes = [int(s) for s in args.sizes.split(",")]
    load_before = os.getloadavg()[0]
    cases = []
    for N, (scenario, frac) in itertools.product(sizes, SCENARIOS.items()):
        f, T, tid, gt, out = path_problem(N, outlier_frac=frac)
        cov = fixed_sigma_covariance(len(f), 0.05)
        step = float(np.mean(np.linalg.norm(np.diff(camera_centers(gt), axis=0), axis=1)))
        for mode, robust in ROUTES:
            if robust == "gnc" and N > args.gnc_max:
                continue
            newest = [int(f.max())]  # the pose_graph node asks for the newest frame's marginal covariance
            if runs > 1:
                fuse(f, T, tid, None, cov, mode=mode, robust=robust, covariance_of=newest,
                     joint_solver=args.joint_solver)  # warm-up
            times = []
            for _ in range(runs):
                t0 = time.perf_counter()
                res = fuse(f, T, tid, None, cov, mode=mode, robust=robust, covariance_of=newest,
                           joint_solver=args.joint_solver)
                times.append((time.perf_counter() - t0) * 1e3)
            ids = res.node_ids[res.fused]
            ate = ate_sim3(res.centres[res.fused], camera_centers(gt)[ids]) / step if len(ids) >= 3 else float("nan")
            cases.append({"scenario": scenario, "frames": N, "edges": int(len(f)), "mode": mode, "robust": robust,
                          "median_ms": round(statistics.median(times), 1), "min_ms": round(min(times), 1),
                          "max_ms": round(max(times), 1), "fused_frames": int(len(ids)),
                          "ate_in_mean_steps": round(ate, 4), "outlier_edges": int(out.sum())})
    print(json.dumps({
        "benchmark": "fusion_time", "runs": runs, "joint_solver": args.joint_solver, "gnc_max_frames": args.gnc_max, "cases": cases, "python": platform.python_version(),
        "numpy": np.__version__, "gtsam": importlib.metadata.version("gtsam"), "cpu_count": os.cpu_count(),
        "loadavg_1min_before_after": [round(load_before, 2), round(os.getloadavg()[0], 2)],
    }))


if __name__ == "__main__":
    main()
