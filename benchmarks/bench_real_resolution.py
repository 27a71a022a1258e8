"""Cost and accuracy of the classical backbone on real photos by working size.

One 5-frame tuple of a Strecha et al. benchmark scene (default fountain-P11, views 0 2 4 6 8), read
at full size (``--scene``: a scene folder with ``images/`` and ``gt_dense_cameras/``), downscaled
to each ``--sizes`` long side (INTER_AREA, ``K`` rescaled with OpenCV pixel centres), run through
the table builder's per-tuple step (classical backbone, its K = 6 orbit, BA, teachers). Prints one
JSON object: per size, the wall time of the tuple and the median / max pose error of its 10 pairs
against the benchmark's cameras, plus the load average (the host is shared).

    python benchmarks/bench_real_resolution.py --scene /path/to/fountain-P11 [--sizes 320,512,1024]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import cv2
import numpy as np

from geocond_core.backbones.classical import ClassicalBackbone
from geocond_core.data.importers import scale_intrinsics
from geocond_core.data.importers.strecha import read_camera_file
from geocond_core.data.table_builder import rows_for_tuple


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", type=Path, required=True)
    ap.add_argument("--views", default="0,2,4,6,8")
    ap.add_argument("--sizes", default="320,512,1024")
    args = ap.parse_args()
    names = sorted(p.name for p in (args.scene / "images").iterdir())
    views = [int(v) for v in args.views.split(",")]
    out = {"scene": args.scene.name, "views": views, "sizes": {}}
    load0 = os.getloadavg()[0]
    for size in (int(s) for s in args.sizes.split(",")):
        imgs, Ks, Ts = [], [], []
        for v in views:
            img = cv2.cvtColor(cv2.imread(str(args.scene / "images" / names[v])), cv2.COLOR_BGR2RGB)
            K, T, _ = read_camera_file(args.scene / "gt_dense_cameras" / (names[v] + ".camera"))
            h, w = img.shape[:2]
            if max(h, w) != size:
                s = size / max(h, w)
                W, H = int(round(w * s)), int(round(h * s))
                img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
                K = scale_intrinsics(K, W / w, H / h)
            imgs.append(img), Ks.append(K), Ts.append(T)
        t0 = time.perf_counter()
        rows = rows_for_tuple(np.stack(imgs), np.stack(Ks), np.stack(Ts), None, None, np.array(views),
                              ClassicalBackbone(), 6, 0)
        out["sizes"][str(size)] = {"image": list(imgs[0].shape[:2]), "seconds": round(time.perf_counter() - t0, 2),
                                   "median_err_deg": round(float(np.median(rows["err_ff"])), 3),
                                   "max_err_deg": round(float(np.max(rows["err_ff"])), 3)}
    out["loadavg_1min"] = [round(load0, 1), round(os.getloadavg()[0], 1)]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
