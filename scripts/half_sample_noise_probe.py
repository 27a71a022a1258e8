#!/usr/bin/env python
"""How much do the published half-sample covariances depend on which halves were drawn? (issue 18)

    python scripts/half_sample_noise_probe.py build/tables/cov-16 --model geocond_core/models/geocond_general.pt
    python scripts/half_sample_noise_probe.py build/tables/real-tuples5 --model geocond_core/models/geocond_real.pt \\
        --fixed-scales                              # a table of scene folders; its factors fitted elsewhere

Re-runs the classical backbone and :func:`geocond_core.control.refine.bundle_adjust` on every tuple of the
table's val and test splits (re-rendered from the table's configuration, or read from its scene folders)
with ``--halves`` half samples (seeded apart from the table's own draws), cuts them into disjoint groups of
``B`` halves for each ``B`` of ``--sizes`` and publishes each group's
:func:`~geocond_core.control.half_samples.half_sample_variances` as the table's ``ba_var`` column would be: the
covariance file's ``ba_scales`` refitted on the val split's group (:func:`~geocond_core.control.covariance_fit.fit_ba_scales`;
``--fixed-scales``: the file's own), the rest of the file as shipped. Prints one JSON line per ``B``: the
test split's trusted edges' rotation / direction NEES median and 95 % coverage, mean / min / max over the
groups, and the fitted factors' range. The spread over groups is what a rebuild of the table on another
machine (where round-off moves which points the adjust-filter passes keep, and with them every half) or
another draw of the halves moves the reported figures by.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np


def _tuples(meta: dict, split: str):
    """``(scene, tuple_index, images, K, frame positions)`` of the table's ``split`` tuples, as the builder made them."""
    from geocond_core.data.scene_folder import load_scene_folder
    from geocond_core.data.synth import render_scene
    from geocond_core.data.table_builder import BuildConfig, _tuple_arrays, folder_tuples, plan_scenes, tuple_windows

    cfg = meta["config"]
    if "folders" in cfg:
        for entry in cfg["folders"]:
            s, path = entry.split("=", 1)
            if s != split:
                continue
            folder = load_scene_folder(path)
            for t, ids in enumerate(folder_tuples(folder, cfg["tuple_size"], cfg["tuples_per_scene"],
                                                  cfg["wide_tuples"], cfg["seed"])):
                images, K, _, _, _, pos = _tuple_arrays(folder, ids)
                yield Path(path).name, t, images, K, pos
        return
    bc = BuildConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg.items()})
    for plan in [p for p in plan_scenes(bc) if p.split == split]:
        seq = render_scene(plan.family, bc.frames_per_scene, bc.trajectory, plan.seed, bc.width, bc.height)
        for t, window in enumerate(tuple_windows(len(seq), bc.tuple_size, bc.tuples_per_scene)):
            w = np.asarray(window)
            yield plan.scene, t, seq.images[w], seq.K[w], w.astype(np.int64)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("table")
    ap.add_argument("--model", required=True)
    ap.add_argument("--halves", type=int, default=64, help="halves drawn per tuple (default 64)")
    ap.add_argument("--sizes", default="8,16,32", help="group sizes B (default 8,16,32)")
    ap.add_argument("--seed", type=int, default=1000, help="seed of the draws (the table's are its tuples' seeds)")
    ap.add_argument("--fixed-scales", action="store_true", help="keep the covariance file's ba_scales")
    args = ap.parse_args()

    from scipy.stats import chi2

    from geocond_core.backbones import make_backbone
    from geocond_core.control.covariance import BLOCKS, load_head_and_covariance, nees
    from geocond_core.control.covariance_fit import fit_ba_scales, recommended_variances, table_errors
    from geocond_core.control.half_samples import half_sample_variances
    from geocond_core.control.refine import bundle_adjust
    from geocond_core.learn.features import conditioning_features
    from geocond_core.pairtable import load_table

    table = load_table(args.table)
    meta = json.loads((Path(args.table) / "meta.json").read_text())
    head, cm = load_head_and_covariance(args.model)
    backbone = make_backbone("classical")
    sizes = [int(b) for b in args.sizes.split(",")]
    splits = ("val", "test")
    halves: dict[str, dict[tuple, tuple]] = {s: {} for s in splits}  # (scene, tuple) -> (BAResult, pairs, positions)
    for split in splits:
        for k, (scene, t, images, K, pos) in enumerate(_tuples(meta, split)):
            res = backbone.run(list(images), K, pos)
            pairs, _ = conditioning_features(res.prediction)
            ba = bundle_adjust(res, half_samples=args.halves, half_sample_seed=args.seed + k)
            halves[split][(scene, t)] = (ba, pairs, pos)

    tables = {s: table.split(s) for s in splits}

    def column(split: str, group: slice) -> np.ndarray:
        """The ``ba_var`` column of the split's rows from the halves ``group`` of every tuple."""
        t = tables[split]
        rows = {}
        for (scene, ti), (ba, pairs, pos) in halves[split].items():
            h = ba.half_sample_extrinsics
            sub = dataclasses.replace(ba, half_sample_extrinsics=None if h is None else h[group])
            for (a, b), v in zip(pairs, half_sample_variances(sub, pairs)):
                rows[(scene, ti, int(pos[a]), int(pos[b]))] = v
        keys = zip(t["scene"].tolist(), t["tuple_index"].tolist(), t["frame_i"].tolist(), t["frame_j"].tolist())
        return np.array([rows.get(key, np.full(5, np.nan)) for key in keys])

    te = {s: table_errors(tables[s], head, None, "half_sample") for s in splits}
    val_kept = ~np.asarray(tables["val"]["lost"], bool)
    for B in sizes:
        figures, scales = [], []
        for g in range(args.halves // B):
            group = slice(g * B, (g + 1) * B)
            val, test = (te[s] | {"ba_var": column(s, group)} for s in splits)
            sc = cm.ba_scales if args.fixed_scales else fit_ba_scales(val, val_kept)
            scales.append([sc["rotation"], sc["direction"]])
            e, var, _ = recommended_variances(test, dataclasses.replace(cm, ba_scales=sc))
            keep, row = test["trusted"], []
            for cols in BLOCKS.values():
                v = nees(e[keep][:, list(cols)], var[keep][:, list(cols)])
                v = v[np.isfinite(v)]
                row += [float(np.median(v)), float(np.mean(v <= chi2.ppf(0.95, len(cols))))]
            figures.append(row)
        f, s = np.array(figures), np.array(scales)
        names = ("rotation_nees_median", "rotation_coverage95", "direction_nees_median", "direction_coverage95")
        print(json.dumps({"half_samples": B, "groups": len(f), "split": "test",
                          **{n: {"mean": round(float(f[:, i].mean()), 3), "min": round(float(f[:, i].min()), 3),
                                 "max": round(float(f[:, i].max()), 3)} for i, n in enumerate(names)},
                          "ba_scales_range": {"rotation": [round(float(s[:, 0].min()), 3), round(float(s[:, 0].max()), 3)],
                                              "direction": [round(float(s[:, 1].min()), 3), round(float(s[:, 1].max()), 3)]}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
