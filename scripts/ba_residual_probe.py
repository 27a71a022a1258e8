#!/usr/bin/env python
"""Does bundle adjustment's own residual explain its covariance's misfit on real photos? (issue 18)

    python scripts/ba_residual_probe.py build/real/strecha/fountain-P11 build/real/strecha/entry-P10

For the first ``--tuples`` 5-frame tuples of each scene folder (the tuples ``scripts/make_real.sh``'s
real-tuples5 table uses: 4 windows of consecutive views, then random subsets), runs the classical
backbone and bundle adjustment with its covariance (unit pixel noise), and prints per tuple, as JSON
lines: BA's mean reprojection error after the solve [px], its observation count, the median rotation /
direction NEES of the tuple's pairs under the unit-noise covariance, and that median divided by the
a-posteriori pixel variance ``(mean error / sqrt(pi / 2))^2`` (the variance factor a residual-based
rescaling would apply). If the residual explained the misfit, the last two figures would be near the
chi2 medians (2.37 / 1.39) and the same for every tuple.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folders", nargs="+", type=Path, help="scene folders with ground-truth poses")
    ap.add_argument("--tuples", type=int, default=8, help="tuples per scene")
    args = ap.parse_args()

    from geocond_core.backbones import make_backbone
    from geocond_core.control import covariance as cov
    from geocond_core.control.ba_covariance import pair_ba_variances
    from geocond_core.control.refine import bundle_adjust
    from geocond_core.data.scene_folder import load_scene_folder
    from geocond_core.data.table_builder import folder_tuples
    from geocond_core.geometry import relative_poses

    backbone = make_backbone("classical")
    for path in args.folders:
        folder = load_scene_folder(path)
        for t_idx, ids in enumerate(folder_tuples(folder, 5, 4, 12, 0)[: args.tuples]):
            pos = np.array([folder.index(i) for i in ids])
            images = [folder.image(i) for i in ids]
            ba = bundle_adjust(backbone.run(images, folder.intrinsics(ids), pos), covariance=True)
            row = {"scene": path.name, "tuple": t_idx, "ba_success": bool(ba.success)}
            if ba.success:
                pairs = np.array([(i, j) for i in range(len(ids)) for j in range(i + 1, len(ids))])
                T_ba = relative_poses(ba.extrinsics, pairs)
                var = pair_ba_variances(ba.relative_covariance, pairs, T_ba)
                phi, delta = cov.error_vectors(T_ba, relative_poses(folder.poses(ids), pairs))
                ok = np.isfinite(var).all(1)
                rot = float(np.median(cov.nees(phi[ok], var[ok][:, :3])))
                dirn = float(np.median(cov.nees(delta[ok], var[ok][:, 3:])))
                s2 = (ba.reprojection_error_after / math.sqrt(math.pi / 2)) ** 2
                row |= {"reprojection_error_px": round(ba.reprojection_error_after, 4),
                        "observations": int(ba.num_observations), "unit_nees_rotation": round(rot, 4),
                        "unit_nees_direction": round(dirn, 4), "residual_scaled_rotation": round(rot / s2, 2),
                        "residual_scaled_direction": round(dirn / s2, 2)}
            print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
