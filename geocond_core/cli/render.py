"""``geocond render``: render a synthetic scene into a scene folder (the user dataset format).

Example::

    geocond render out/room0 --family indoor --frames 20 --trajectory mixed --seed 0

writes ``out/room0/scene.json`` with images, ground-truth depth, intrinsics and
camera-from-world poses, and ``meta`` = family, trajectory, seed, size and the per-frame
trajectory regime.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from geocond_core import __version__


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``render`` subcommand."""
    from geocond_core.data.synth.scenes import FAMILIES
    from geocond_core.data.synth.trajectories import TRAJECTORIES

    p = subparsers.add_parser(
        "render", help="render a synthetic scene with ground truth into a scene folder",
        description="Render a deterministic synthetic scene (images, z-depth, intrinsics, "
                    "camera-from-world poses) into OUT/scene.json + images/ + depth/. Frames are written as "
                    "they are rendered; sizes are bounded (GEOCOND_MAX_IMAGE_PIXELS, GEOCOND_MAX_FRAMES).")
    p.add_argument("out", metavar="OUT", type=Path, help="output scene folder")
    p.add_argument("--family", default="indoor", choices=FAMILIES, help="scene family")
    p.add_argument("--frames", default=12, type=int, help="number of frames (>= 1)")
    p.add_argument("--trajectory", default="mixed", choices=TRAJECTORIES, help="camera trajectory regime")
    p.add_argument("--seed", default=0, type=int, help="scene / trajectory seed (>= 0)")
    p.add_argument("--width", type=int, default=320, help="image width in pixels")
    p.add_argument("--height", type=int, default=240, help="image height in pixels")
    p.add_argument("--overwrite", action="store_true", help="replace an existing scene.json in OUT")
    p.add_argument("--quiet", action="store_true", help="no progress bar (there is none without a terminal either)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Check the arguments and OUT, then render frame by frame into OUT; returns the exit status.

    Bad arguments, an OUT holding a symbolic link or not writable, and sizes above the limits
    raise :class:`~geocond_core.errors.GeoCondError` subclasses before anything is rendered (the
    ``geocond`` main turns them into one line and exit status 2)."""
    from geocond_core.errors import InputError
    from geocond_core.data.scene_folder import SCENE_FILE
    from geocond_core.data.synth.render import render_scene_to_folder

    for name, lo in (("frames", 1), ("width", 8), ("height", 8), ("seed", 0)):
        if getattr(args, name) < lo:
            raise InputError(f"--{name} must be >= {lo}, got {getattr(args, name)}")
    out: Path = args.out
    if (out / SCENE_FILE).exists() and not args.overwrite:
        raise InputError(f"{out / SCENE_FILE} exists (use --overwrite)")
    t0 = time.perf_counter()
    meta = {"generator": f"geocond_core.data.synth {__version__}", "depth_units": "m", "invalid_depth": 0.0}
    folder = render_scene_to_folder(out, args.family, args.frames, args.trajectory, args.seed, args.width,
                                    args.height, meta=meta, overwrite=args.overwrite, progress=not args.quiet)
    t1 = time.perf_counter()
    print(f"wrote {len(folder)} frames ({args.family}, {args.trajectory}, seed {args.seed}, "
          f"{args.width}x{args.height}) to {out} in {t1 - t0:.1f} s")
    return 0
