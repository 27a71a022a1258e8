#!/usr/bin/env python
"""How accurate is bundle adjustment with another robust loss? (issue 18)

    python scripts/ba_loss_probe.py build/real/strecha/castle-P19 build/real/strecha/castle-P30 \\
        build/real/strecha/fountain-P11 --rendered 1 --setting loss=cauchy,loss_scale_px=1,outlier_px=2

Runs the classical backbone once per 5-frame tuple and :func:`geocond_core.control.refine.bundle_adjust`
on it as shipped and with each ``--setting`` (keyword arguments of
:func:`~geocond_core.control.refine.bundle_adjust_tracks`, ``name=value`` joined by commas), and prints
one JSON line per scene and setting: the median and 75th percentile of the relative rotation and
translation-direction errors (degrees) of every pair BA placed, BA's failures, and the half-sample
variances' rotation NEES median (the shipped scale of none: raw) when ``--nees`` is given. Tuples of a
scene folder: 4 windows of consecutive frames spread over it and 6 random subsets (seed 0), as
``scripts/make_real.sh`` builds them; ``--rendered N``: also the rendered tuples of
``benchmarks/bench_refine.py`` (three families x forward / orbit / tiny_baseline, ``N`` seeds), pooled.
Choose settings on training and validation scenes only.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def _setting(text: str) -> dict:
    out = {}
    for part in filter(None, text.split(",")):
        key, _, value = part.partition("=")
        try:
            out[key] = float(value) if key.endswith("_px") else value
        except ValueError:
            raise SystemExit(f"--setting {text!r}: {key} needs a number") from None
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folders", type=Path, nargs="*", help="scene folders with ground truth (geocond import)")
    ap.add_argument("--rendered", type=int, default=0, help="seeds of rendered tuples (bench_refine's)")
    ap.add_argument("--setting", action="append", default=[], help="bundle_adjust_tracks keywords, e.g. "
                    "loss=cauchy,loss_scale_px=1,outlier_px=2 (repeatable)")
    ap.add_argument("--nees", action="store_true", help="also the raw half-sample rotation NEES (slower)")
    args = ap.parse_args()

    from geocond_core.backbones.classical import ClassicalBackbone
    from geocond_core.control.covariance import error_vectors, nees
    from geocond_core.control.half_samples import half_sample_variances
    from geocond_core.control.refine import bundle_adjust
    from geocond_core.data.scene_folder import load_scene_folder
    from geocond_core.data.synth import render_scene
    from geocond_core.geometry import relative_poses
    from geocond_core.learn.features import all_pairs

    settings = {"shipped": {}, **{s: _setting(s) for s in args.setting}}
    backbone = ClassicalBackbone()
    pairs = all_pairs(5)
    groups: dict[str, list] = {}
    for folder in args.folders:
        sf = load_scene_folder(folder)
        ids, rng = sf.ids, np.random.default_rng(0)
        tuples = [tuple(ids[i:i + 5]) for i in np.linspace(0, len(ids) - 5, 4).astype(int)]
        tuples += [tuple(ids[k] for k in sorted(rng.choice(len(ids), 5, replace=False))) for _ in range(6)]
        groups[folder.name] = [([sf.image(i) for i in t], sf.intrinsics(t), sf.poses(t)) for t in tuples]
    if args.rendered:
        groups["rendered"] = [(list(seq.images), seq.K, seq.cam_from_world)
                              for fam in ("indoor", "object", "outdoor")
                              for traj in ("forward", "orbit", "tiny_baseline") for s in range(args.rendered)
                              for seq in [render_scene(fam, 5, traj, s)]]
    for name, tuples in groups.items():
        rows = {k: {"rot": [], "dir": [], "nees": [], "failed": 0} for k in settings}
        for images, K, gt in tuples:
            result = backbone.run(images, K)
            T_gt = relative_poses(gt, pairs)
            for key, kwargs in settings.items():
                ba = bundle_adjust(result, half_samples=32 if args.nees else 0, **kwargs)
                if not ba.success:
                    rows[key]["failed"] += 1
                    continue
                placed = ~ba.prediction.lost
                ok = placed[pairs[:, 0]] & placed[pairs[:, 1]]
                phi, delta = error_vectors(relative_poses(ba.extrinsics, pairs[ok]), T_gt[ok])
                rows[key]["rot"].append(np.degrees(np.linalg.norm(phi, axis=1)))
                rows[key]["dir"].append(np.degrees(np.linalg.norm(delta, axis=1)))
                if args.nees:
                    v = half_sample_variances(ba, pairs[ok])
                    rows[key]["nees"].append(nees(phi, v[:, :3]))
        for key, r in rows.items():
            rot, dirs = (np.concatenate(r[c]) if r[c] else np.zeros(0) for c in ("rot", "dir"))
            line = {"scene": name, "setting": key, "tuples": len(tuples), "failed": r["failed"], "pairs": len(rot),
                    "rotation_deg_median": round(float(np.median(rot)), 3),
                    "rotation_deg_p75": round(float(np.quantile(rot, 0.75)), 3),
                    "direction_deg_median": round(float(np.nanmedian(dirs)), 3),
                    "direction_deg_p75": round(float(np.nanquantile(dirs, 0.75)), 3)}
            if args.nees:
                n = np.concatenate(r["nees"])
                line["raw_rotation_nees_median"] = round(float(np.nanmedian(n)), 2)
            print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
