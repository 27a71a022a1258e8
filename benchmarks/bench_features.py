"""Benchmark of the seven conditioning features: one 5-frame tuple, all 10 pairs, 518 x 392 depth.

Prints one JSON object. Target (issue 19) on the 2-core CPU: median <= 2.5 ms per tuple (issue 3:
5 ms) and peak memory <= 200 MB. Besides the wall-clock median the JSON gives the median CPU time
of the calling thread (``cpu_median_ms``, ``time.thread_time``), which a loaded shared host
inflates less than the wall clock (waiting for a core is not counted; cache contention is). The scene is a ray-cast room (inside of a box) seen by 5 cameras with a
4-iteration camera head (as VGGT), 5 % invalid pixels; depth maps are exactly consistent, so
co-visibility and parallax do real work.

Usage: ``python benchmarks/bench_features.py [--runs 50] [--stride 8] [--baseline DIR]``

``--baseline DIR`` (a checkout of the code before a change, e.g. ``git worktree add DIR <commit>``
outside the repo) also loads ``DIR/geocond_core/features.py`` and times its
``conditioning_features`` call by call in alternation with the current one (a slow moment of a
shared host hits both alike): both medians, their ratio, the largest feature difference between
the two and the load average are added to the JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from geocond_core import geometry as g  # noqa: E402
from geocond_core.learn.features import DEFAULT_STRIDE, FEATURE_NAMES, conditioning_features  # noqa: E402
from geocond_core.prediction import Prediction  # noqa: E402

TARGET_MS = 2.5
"""Median per tuple (issue 19)."""


def room_tuple(S: int = 5, H: int = 392, W: int = 518, L: int = 4, seed: int = 0) -> Prediction:
    rng = np.random.default_rng(seed)
    K = np.array([[0.9 * W, 0, (W - 1) / 2], [0, 0.9 * W, (H - 1) / 2], [0, 0, 1.0]])
    lo, hi = np.array([-3.0, -2.0, -4.0]), np.array([3.0, 2.0, 4.0])
    eyes = rng.uniform(-0.6, 0.6, size=(S, 3))
    targets = np.stack([rng.uniform(-1.5, 1.5, S), rng.uniform(-1, 1, S), np.full(S, 4.0)], 1)
    E = g.look_at(eyes, targets)
    rows, cols = np.mgrid[0:H, 0:W].astype(np.float64)
    pix = np.stack([cols, rows, np.ones_like(cols)], -1) @ np.linalg.inv(K).T
    depth = np.empty((S, H, W))
    for s in range(S):
        d = pix @ E[s, :3, :3]
        c = g.camera_centers(E[s])
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(d > 0, (hi - c) / d, np.where(d < 0, (lo - c) / d, np.inf))
        depth[s] = t.min(-1)
    valid = rng.random(depth.shape) > 0.05
    conf = rng.random(depth.shape)
    its = [E]
    for _ in range(L - 1):
        its.insert(0, g.make_se3(g.so3_exp(rng.normal(size=(S, 3)) * 0.02), rng.normal(size=(S, 3)) * 0.05) @ its[0])
    return Prediction.from_arrays(E, K, depth, conf, valid, iterations=np.stack(its), backbone="bench-room")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=50, help="timed runs (median reported, >= 20)")
    ap.add_argument("--stride", type=int, default=DEFAULT_STRIDE, help="pixel stride")
    ap.add_argument("--baseline", type=Path, default=None, help="checkout of the code before, timed alternately")
    args = ap.parse_args()
    runs = max(20, args.runs)

    t0 = time.perf_counter()
    pred = room_tuple()
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    pred.replace(backbone="revalidate")
    validate_ms = (time.perf_counter() - t0) * 1e3

    old = _baseline_features(args.baseline) if args.baseline else None
    for _ in range(5):  # warm-up
        conditioning_features(pred, stride=args.stride)
        if old is not None:
            old(pred, stride=args.stride)
    times, old_times, cpu, old_cpu = [], [], [], []
    load0 = os.getloadavg()[0]
    for _ in range(runs):
        if old is not None:
            t0, c0 = time.perf_counter(), time.thread_time()
            _, old_phi = old(pred, stride=args.stride)
            old_times.append((time.perf_counter() - t0) * 1e3)
            old_cpu.append((time.thread_time() - c0) * 1e3)
        t0, c0 = time.perf_counter(), time.thread_time()
        pairs, phi = conditioning_features(pred, stride=args.stride)
        times.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.thread_time() - c0) * 1e3)
    load1 = os.getloadavg()[0]

    tracemalloc.start()
    conditioning_features(pred, stride=args.stride)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss_peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB
    try:
        import psutil

        rss_now_mb = psutil.Process(os.getpid()).memory_info().rss / 2**20
    except ImportError:  # pragma: no cover
        rss_now_mb = float("nan")

    # accuracy of the subsampled features against every pixel (stride 1)
    _, full = conditioning_features(pred, stride=1)
    err = np.abs(phi - full)

    out = {
        "benchmark": "features_per_tuple",
        "frames": pred.S,
        "pairs": int(pairs.shape[0]),
        "depth_hw": [pred.H, pred.W],
        "iterations": pred.L,
        "stride": args.stride,
        "samples_per_frame": int(np.ceil(pred.H / args.stride) * np.ceil(pred.W / args.stride)),
        "runs": runs,
        "median_ms": round(statistics.median(times), 3),
        "p90_ms": round(float(np.percentile(times, 90)), 3),
        "min_ms": round(min(times), 3),
        "cpu_median_ms": round(statistics.median(cpu), 3),
        "target_ms": TARGET_MS,
        "meets_time_target": statistics.median(times) <= TARGET_MS,
        "tracemalloc_peak_mb_per_call": round(peak / 2**20, 2),
        "process_peak_rss_mb": round(rss_peak_mb, 1),
        "process_rss_mb": round(rss_now_mb, 1),
        "target_mb": 200.0,
        "meets_memory_target": rss_peak_mb <= 200.0,
        "prediction_validation_ms": round(validate_ms, 2),
        "scene_build_s": round(build_s, 2),
        "max_abs_err_vs_stride1": {
            "parallax_deg": round(float(err[:, 0].max()), 4),
            "covisibility": round(float(err[:, 1].max()), 4),
            "baseline": round(float(err[:, 2].max()), 5),
        },
        "loadavg_1min": [round(load0, 2), round(load1, 2)],
        "python": platform.python_version(),
        "numpy": np.__version__,
        "cpu_count": os.cpu_count(),
    }
    if old is not None:
        out["baseline"] = {
            "path": str(args.baseline),
            "median_ms": round(statistics.median(old_times), 3),
            "p90_ms": round(float(np.percentile(old_times, 90)), 3),
            "min_ms": round(min(old_times), 3),
            "cpu_median_ms": round(statistics.median(old_cpu), 3),
            "ratio_median": round(statistics.median(times) / statistics.median(old_times), 3),
            "ratio_cpu_median": round(statistics.median(cpu) / statistics.median(old_cpu), 3),
            "max_abs_feature_diff": {n: float(np.abs(old_phi[:, k] - phi[:, k]).max())
                                     for k, n in enumerate(FEATURE_NAMES)},
        }
    print(json.dumps(out))


def _baseline_features(root: Path):
    """``conditioning_features`` of the features module of ``root`` (``geocond_core/learn/features.py``,
    or ``geocond_core/features.py`` before the layered layout), loaded as a sibling module of this
    tree's package (its imports resolve here: only the features code differs)."""
    import importlib.util

    for rel, name in (("geocond_core/learn/features.py", "geocond_core.learn._baseline_features"),
                      ("geocond_core/features.py", "geocond_core._baseline_features")):
        path = root / rel
        if path.is_file():
            break
    else:
        raise SystemExit(f"--baseline: neither {root}/geocond_core/learn/features.py nor .../features.py exists")
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # (dataclasses look their module up while the class is built)
    spec.loader.exec_module(mod)
    return mod.conditioning_features


if __name__ == "__main__":
    main()
