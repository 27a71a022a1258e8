"""Render speed of geocond_core.data.synth: median milliseconds per 320 x 240 frame per family.

Prints one JSON object. Target: <= 50 ms per frame (issue 4). Scene construction (texture
generation) is reported separately; it happens once per scene.

    python benchmarks/bench_render.py [--frames 12] [--width 320] [--height 240]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from geocond_core.data.synth import (  # noqa: E402
    FAMILIES,
    default_intrinsics,
    make_scene,
    make_trajectory,
    render_frame,
)

TARGET_MS = 50.0
TRAJ = {"indoor": "mixed", "object": "orbit", "outdoor": "mixed"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    out: dict = {"benchmark": "render", "width": a.width, "height": a.height,
                 "frames_per_family": a.frames, "target_ms": TARGET_MS,
                 "cpu_count": os.cpu_count(), "machine": platform.machine(), "families": {}}
    ok = True
    for fam in FAMILIES:
        t0 = time.perf_counter()
        scene = make_scene(fam, a.seed)
        t_scene = time.perf_counter() - t0
        traj = make_trajectory(scene, TRAJ[fam], a.frames, a.seed)
        K = default_intrinsics(a.width, a.height, scene.hfov_deg)
        render_frame(scene, K, traj.cam_from_world[0], a.width, a.height)  # warm-up
        times = []
        for i, T in enumerate(traj.cam_from_world):
            t0 = time.perf_counter()
            render_frame(scene, K, T, a.width, a.height, noise_seed=i)
            times.append((time.perf_counter() - t0) * 1e3)
        med = float(np.median(times))
        ok &= med <= TARGET_MS
        out["families"][fam] = {
            "trajectory": TRAJ[fam], "median_ms": round(med, 2),
            "p90_ms": round(float(np.percentile(times, 90)), 2),
            "max_ms": round(float(np.max(times)), 2), "scene_build_s": round(t_scene, 3),
            "primitives": len(scene.primitives), "atlas_mtexels": round(
                scene.atlas.texels.shape[0] / 1e6, 2)}
    out["meets_target"] = bool(ok)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
