#!/usr/bin/env python
"""A pair table of the first N rendered scenes of ``make model``'s plan, with another backbone.

    python scripts/build_backbone_table.py --backbone classical-silent --family outdoor --scenes 16 \
        --out build/tables/silent-outdoor-16 [--workers 1]

Unlike ``geocond dataset build --backbone NAME --family outdoor`` (whose outdoor scenes then get the
seeds of a one-family plan), the scenes are those of ``build/tables/mix-80`` (same seeds and splits: the plan of
``geocond dataset build --family indoor --family object --family outdoor --scenes 80 --seed 0``,
here restricted to ``--family`` and scene indices ``< --scenes``), so a table of the classical
backbone and one of ``classical-silent`` hold the same images. Every tuple runs exactly
``geocond_core.data.table_builder.rows_for_tuple`` (backbone from the registry, its K = 6 frame
permutations for the orbit teacher, BA, teachers). Resumable: finished scenes' shards are kept.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path

MIX_FAMILIES = ("indoor", "object", "outdoor")


def _job(args):
    import cv2

    from geocond_core.backbones import make_backbone
    from geocond_core.data.table_builder import scene_rows

    cv2.setNumThreads(1)
    plan, config, backbone = args
    t0 = time.perf_counter()
    return plan.scene, scene_rows(plan, config, make_backbone(backbone)), time.perf_counter() - t0


def main(argv=None) -> int:
    from geocond_core.pairtable import load_table, shard_path, write_shard
    from geocond_core.data.table_builder import BuildConfig, plan_scenes

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backbone", default="classical-silent", help="registry name (geocond_core.backbones)")
    ap.add_argument("--family", action="append", choices=MIX_FAMILIES, help="families (repeatable; default outdoor)")
    ap.add_argument("--scenes", type=int, required=True, help="first N scenes of each family of the 80-scene plan")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args(argv)
    families = tuple(args.family or ("outdoor",))
    config = BuildConfig(families=MIX_FAMILIES, scenes=80, seed=0, name="mix-80", backbone=args.backbone)
    plans = [p for p in plan_scenes(config) if p.family in families and p.index < args.scenes]
    meta = {"format": "geocond-pair-table", "format_version": 1, "backbone": args.backbone,
            "name": args.out.name, "config": asdict(config), "families": list(families),
            "subset": {"families": list(families), "scenes": args.scenes,
                       "command": "python scripts/build_backbone_table.py " + " ".join(sys.argv[1:])}}
    args.out.mkdir(parents=True, exist_ok=True)
    meta_path = args.out / "meta.json"
    if meta_path.is_file() and json.loads(meta_path.read_text())["backbone"] != args.backbone:
        raise SystemExit(f"{args.out}: holds a table of another backbone; use a new folder")
    meta_path.write_text(json.dumps(meta, indent=2) + "\n")
    todo = [p for p in plans if not shard_path(args.out, p.scene).is_file()]
    jobs = [(p, config, args.backbone) for p in todo]
    done = len(plans) - len(todo)
    with ProcessPoolExecutor(max_workers=max(1, args.workers)) as pool:
        for scene, rows, dt in pool.map(_job, jobs):
            write_shard(args.out, scene, rows)
            done += 1
            print(f"{scene}: {len(rows['scene'])} pairs, lost pairs {int(rows['lost'].sum())}, {dt:.0f} s "
                  f"({done}/{len(plans)})", flush=True)
    table = load_table(args.out)
    print(f"{args.out}: {len(table)} pairs from {len(table.scenes)} scenes ({args.backbone})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
