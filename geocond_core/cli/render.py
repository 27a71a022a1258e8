"""``geocond render``: render a synthetic scene into a scene folder (the user dataset format).

Example::

    geocond render out/room0 --family indoor --frames 20 --trajectory mixed --seed 0

writes ``out/room0/scene.json`` with images, ground-truth depth, intrinsics and
camera-from-world poses, and ``meta`` = family, trajectory, seed, size and the per-frame
trajectory regime.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from geocond_core import __version__


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``render`` subcommand."""
    from geocond_core.synth.scenes import FAMILIES
    from geocond_core.synth.trajectories import TRAJECTORIES

    p = subparsers.add_parser(
        "render", help="render a synthetic scene with ground truth into a scene folder",
        description="Render a deterministic synthetic scene (images, z-depth, intrinsics, "
                    "camera-from-world poses) into OUT/scene.json + images/ + depth/.")
    p.add_argument("out", metavar="OUT", type=Path, help="output scene folder")
    p.add_argument("--family", required=True, choices=FAMILIES, help="scene family")
    p.add_argument("--frames", required=True, type=int, help="number of frames (>= 1)")
    p.add_argument("--trajectory", required=True, choices=TRAJECTORIES,
                   help="camera trajectory regime")
    p.add_argument("--seed", required=True, type=int, help="scene / trajectory seed (>= 0)")
    p.add_argument("--width", type=int, default=320, help="image width in pixels")
    p.add_argument("--height", type=int, default=240, help="image height in pixels")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing scene.json in OUT")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Render and write the folder; returns the exit status (2 on bad arguments)."""
    from geocond_core.scene_folder import SCENE_FILE, write_scene_folder
    from geocond_core.synth.render import render_scene

    for name, lo in (("frames", 1), ("width", 8), ("height", 8), ("seed", 0)):
        if getattr(args, name) < lo:
            print(f"geocond render: error: --{name} must be >= {lo}", file=sys.stderr)
            return 2
    out: Path = args.out
    if (out / SCENE_FILE).exists() and not args.overwrite:
        print(f"geocond render: error: {out / SCENE_FILE} exists (use --overwrite)",
              file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    seq = render_scene(args.family, args.frames, args.trajectory, args.seed, args.width,
                       args.height)
    t1 = time.perf_counter()
    meta = dict(seq.meta)
    meta.update(regime=[str(r) for r in seq.regime], generator=f"geocond_core.synth {__version__}",
                depth_units="m", invalid_depth=0.0)
    write_scene_folder(out, seq.images, seq.K, seq.cam_from_world, seq.depth, meta=meta,
                       overwrite=args.overwrite)
    print(f"wrote {len(seq)} frames ({args.family}, {args.trajectory}, seed {args.seed}, "
          f"{args.width}x{args.height}) to {out} in {t1 - t0:.1f} s")
    return 0
