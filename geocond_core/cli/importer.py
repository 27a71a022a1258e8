"""``geocond import {colmap,nerfstudio,pairs,sfm,strecha}``: other datasets -> scene folders.

Each action writes a scene folder (:mod:`geocond_core.data.scene_folder`) that ``geocond eval`` and
``geocond dataset build --from`` read. Source images are copied into the folder (byte for byte)
unless they are rewritten (``--max-size`` downscaling, undistortion, EXIF turns).
A malformed input prints one line naming the file (and line) and exits with status 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("import", help="import COLMAP, nerfstudio, pair lists, SfM or Strecha data as scene folders",
                       description="Write scene folders (scene.json + images) from other datasets' camera files. "
                                   "Pixel convention: COLMAP / nerfstudio / instant-ngp centres at (0.5, 0.5) are "
                                   "shifted to OpenCV's (0, 0).")
    isub = p.add_subparsers(dest="import_command", metavar="FORMAT", required=True)

    def common(q: argparse.ArgumentParser) -> None:
        q.add_argument("out", type=Path, help="output scene folder")
        q.add_argument("--max-size", type=int, default=None,
                       help="downscale images whose longer side exceeds this (written as PNG, K rescaled)")
        q.add_argument("--overwrite", action="store_true", help="replace an existing scene.json")
        q.set_defaults(func=run)

    c = isub.add_parser("colmap", help="a COLMAP sparse model (text or binary)",
                        description="Import a COLMAP model read with pycolmap; SIMPLE_RADIAL / RADIAL / OPENCV "
                                    "cameras are undistorted to pinhole (images rewritten).")
    c.add_argument("sparse", type=Path, help="folder with cameras/images(.txt|.bin)")
    c.add_argument("--images", type=Path, required=True, help="image folder the model's names are relative to")
    c.add_argument("--no-undistort", action="store_true", help="refuse distorted camera models instead")
    common(c)
    n = isub.add_parser("nerfstudio", help="a nerfstudio / instant-ngp transforms.json")
    n.add_argument("transforms", type=Path, help="transforms.json (or its folder)")
    common(n)
    q = isub.add_parser("pairs", help="a SuperGlue / LoFTR relative-pose pair list",
                        description="Lines: name0 name1 rot0 rot1 K0[9] K1[9] T_0to1[16]; one 2-frame tuple per pair.")
    q.add_argument("pairs", type=Path, help="pair list (text)")
    q.add_argument("--images", type=Path, required=True, help="folder the image names are relative to")
    common(q)
    s = isub.add_parser("sfm", help="reference poses for a folder of photos by structure from motion (pycolmap)",
                        description="pycolmap SIFT, exhaustive matching and incremental mapping over all images; the "
                                    "largest model is kept; refused when < 80%% of the images register or the mean "
                                    "reprojection error is > 1.5 px.")
    s.add_argument("images", type=Path, help="folder of images")
    s.add_argument("--camera-model", default="SIMPLE_RADIAL", help="COLMAP camera model (default SIMPLE_RADIAL)")
    s.add_argument("--per-image-camera", action="store_true", help="one camera per image (default: one shared)")
    s.add_argument("--min-registered", type=float, default=0.8,
                   help="smallest fraction of the images that must register")
    s.add_argument("--max-reproj", type=float, default=1.5, help="max mean reprojection error (px)")
    s.add_argument("--threads", type=int, default=-1, help="pycolmap threads (-1: all cores)")
    common(s)
    t = isub.add_parser("strecha", help="the Strecha et al. 2008 benchmark (openMVG/SfM_quality_evaluation layout)",
                        description="DIR: one scene (images/, gt_dense_cameras/) or a folder of scenes (each written "
                                    "to OUT/<scene>).")
    t.add_argument("dir", type=Path)
    common(t)


def run(args: argparse.Namespace) -> int:
    from geocond_core.data import importers

    kw = {"max_size": args.max_size, "overwrite": args.overwrite}
    cmd = args.import_command
    try:
        if cmd == "colmap":
            folders = [importers.import_colmap(args.sparse, args.images, args.out, undistort=not args.no_undistort, **kw)]
        elif cmd == "nerfstudio":
            folders = [importers.import_nerfstudio(args.transforms, args.out, **kw)]
        elif cmd == "pairs":
            folders = [importers.import_pairs(args.pairs, args.images, args.out, **kw)]
        elif cmd == "sfm":
            folders = [importers.import_sfm(args.images, args.out, camera_model=args.camera_model,
                                            single_camera=not args.per_image_camera,
                                            min_registered=args.min_registered, max_reproj_px=args.max_reproj,
                                            num_threads=args.threads, **kw)]
        else:
            folders = importers.import_strecha(args.dir, args.out, **kw)
    except (importers.ImportFormatError, FileExistsError) as e:
        print(f"geocond import {cmd}: error: {e}", file=sys.stderr)
        return 2
    for f in folders:
        extra = ""
        if "sfm" in f.meta:
            st = f.meta["sfm"]
            extra = (f"; SfM registered {st['registered']}/{st['images']}, mean reprojection "
                     f"{st['mean_reprojection_px']:.2f} px")
        print(f"{f.root}: {len(f)} frames{extra}")
    return 0
