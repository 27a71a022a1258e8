"""``geocond dataset build``: render scenes, run the backbone, BA and teachers, write a pair table."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any, Callable

from geocond_core.executors import add_executor_arguments, executor_from_args


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dataset", help="build pair tables for training and evaluation")
    dsub = p.add_subparsers(dest="dataset_command", metavar="ACTION", required=True)
    b = dsub.add_parser("build", help="render scenes (or read scene folders) and write one row per image pair",
                        description="Render scenes (--family) or read scene folders (--from: rendered or imported), "
                                    "run a backbone (and its K frame permutations), bundle adjustment and the "
                                    "teachers; write a resumable, scene-disjoint table.")
    b.add_argument("--family", action="append",
                   help="scene family to render: indoor, object or outdoor (repeatable)")
    b.add_argument("--from", dest="from_", action="append", metavar="[SPLIT=]FOLDER",
                   help="scene folder, or folder of scene folders, to build from instead of rendering (repeatable); "
                        "SPLIT=FOLDER (train/val/test) fixes its split, otherwise scenes are split by place "
                        "(scene.json meta.place, else the scene) with --seed")
    b.add_argument("--backbone", default="classical", help="registered backbone (geocond_core.backbones)")
    b.add_argument("--weights", default=None, help="the backbone's checkpoint, for backbones that need one")
    b.add_argument("--wide-tuples", type=int, default=0,
                   help="--from: random frame subsets per scene drawn across the whole scene, besides the "
                        "--tuples-per-scene windows of consecutive frames")
    b.add_argument("--no-cycle", action="store_true",
                   help="skip the cycle teacher of a non-classical backbone (one 2-frame pass per pair)")
    b.add_argument("--scenes", type=int, default=20, help="scenes per family (default 20)")
    b.add_argument("--tuple-size", type=int, default=5, help="frames per backbone pass S (default 5)")
    b.add_argument("--tuples-per-scene", type=int, default=4, help="backbone passes (tuples) per scene")
    b.add_argument("--frames", type=int, default=14, help="frames rendered per scene")
    b.add_argument("--trajectory", default="mixed", help="trajectory regime of the rendered scenes")
    b.add_argument("--width", type=int, default=320, help="rendered image width in pixels")
    b.add_argument("--height", type=int, default=240, help="rendered image height in pixels")
    b.add_argument("--permutations", type=int, default=6, help="K of the orbit teacher (0: no orbit teacher, one pass)")
    b.add_argument("--seed", type=int, default=0, help="seed of the scenes, trajectories and splits")
    add_executor_arguments(b, workers=2, what="scene")
    b.add_argument("--out", type=Path, required=True, help="table folder (resumes if it exists)")
    b.add_argument("--quiet", action="store_true", help="no progress bar (there is none without a terminal either)")
    b.set_defaults(func=run_build)


def _progress(args: argparse.Namespace) -> bool:
    """A progress bar unless ``--quiet`` or stderr is not a terminal (logs, pipes, CI)."""
    return not args.quiet and sys.stderr.isatty()


def run_build(args: argparse.Namespace) -> int:
    if bool(args.family) == bool(args.from_):
        raise SystemExit("geocond dataset build: give either --family (render scenes) or --from (scene folders)")
    if args.from_:
        return _run_build_from(args)
    from geocond_core.data.table_builder import BuildConfig, build_table

    config = BuildConfig(families=tuple(args.family), scenes=args.scenes, frames_per_scene=args.frames,
                         tuple_size=args.tuple_size, tuples_per_scene=args.tuples_per_scene,
                         trajectory=args.trajectory, width=args.width, height=args.height, seed=args.seed,
                         orbit_permutations=args.permutations, name=args.out.name, backbone=args.backbone,
                         weights=args.weights)
    return _build_and_summarise(args, build_table, config)


def _run_build_from(args: argparse.Namespace) -> int:
    """``--from``: a table from scene folders (rendered or imported)."""
    from geocond_core.data.table_builder import FolderBuildConfig, build_table_from_folders

    config = FolderBuildConfig(folders=tuple(args.from_), tuple_size=args.tuple_size,
                               tuples_per_scene=args.tuples_per_scene, wide_tuples=args.wide_tuples,
                               orbit_permutations=args.permutations, cycle=not args.no_cycle,
                               backbone=args.backbone, weights=args.weights, seed=args.seed, name=args.out.name)
    return _build_and_summarise(args, build_table_from_folders, config)


def _build_and_summarise(args: argparse.Namespace, build: Callable[..., Any], config: Any) -> int:
    """Run ``build(args.out, config, ...)`` on the chosen executor and print a one-line summary."""
    t0 = time.perf_counter()
    try:
        executor = executor_from_args(args)
    except ValueError as exc:
        raise SystemExit(f"geocond dataset build: {exc}") from None
    with executor:
        table = build(args.out, config, progress=_progress(args), executor=executor)
    dt = time.perf_counter() - t0
    import numpy as np

    splits = {s: int((table["split"] == s).sum()) for s in ("train", "val", "test")}
    print(f"{args.out}: {len(table)} pairs from {len(table.scenes)} scenes {splits}; "
          f"median FF error {np.median(table['err_ff']):.2f} deg; {dt:.0f} s")
    return 0
