"""``geocond covariance fit|eval|fusion``: learn, calibrate and check the per-edge 6x6 covariance.

* ``fit TABLE --model CKPT``: trains :class:`geocond_core.control.covariance.CovarianceModel` on the
  table's train split (the head's ``u, g`` as inputs), early-stops and calibrates it on the val
  split, writes ``--out`` (default: beside the checkpoint, ``X.pt`` -> ``X.cov.json``, where the
  predictor finds it). When the table has the column of ``--ba-source`` (``half_sample``: ``ba_hs_var``,
  the half-sample variances; ``hessian``: ``ba_var``, BA's own for unit pixel noise) it also calibrates
  those variances for the refined edges (``ba_scales``); ``--ba-only`` does only that, on the existing
  model file (its learned part unchanged).
* ``eval TABLE --model CKPT --report DIR``: NEES and ellipsoid coverage per split and family
  (:func:`geocond_core.evaluation.covariance_consistency.covariance_consistency`), ``report.md``, ``metrics.json`` and plots;
  with ``ba_scales`` also the learned part alone on the same edges.
* ``fusion --model CKPT --report DIR``: ATE of full-pose fusion with one fixed sigma, inlier-count sigmas
  and GeoCond covariances at equal coverage (:mod:`geocond_core.experiments.fusion`) on rendered streams,
  or on scene folders (real photos in file order) with ``--val-folder`` / ``--test-folder``;
  ``report.md``, ``metrics.json`` and the fused trajectories' figure.

The table needs the ``psi_gt`` column (tables built by this version of ``geocond dataset build``).
"""

from __future__ import annotations

import argparse
import shlex
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("covariance", help="learn / calibrate / check the per-edge 6x6 covariance",
                       description=__doc__.split("\n\n")[0])
    cmd = p.add_subparsers(dest="covariance_command", metavar="{fit,eval,fusion}")
    f = cmd.add_parser("fit", help="train on the train split, calibrate on the val split")
    f.add_argument("table", type=Path)
    f.add_argument("--model", type=Path, required=True, help="head checkpoint whose u, g the model reads")
    f.add_argument("--family", action="append", help="use these families only (repeatable)")
    f.add_argument("--out", type=Path, default=None, help="output file (default: <model>.cov.json)")
    f.add_argument("--seed", type=int, default=0, help="seed of the fit")
    f.add_argument("--hidden", type=int, default=16, help="hidden width of the covariance model")
    f.add_argument("--ba-only", action="store_true",
                   help="only calibrate the BA variances of refined edges (--ba-source) on the val split, into "
                        "the existing model file (default: <model>.cov.json)")
    f.add_argument("--ba-source", default="half_sample", choices=["half_sample", "hessian"],
                   help="the BA variances refined edges publish: half-sample (table column ba_hs_var) or BA's "
                        "Hessian for unit pixel noise (ba_var); default half_sample")
    f.set_defaults(func=run_fit)
    e = cmd.add_parser("eval", help="NEES / coverage per split")
    e.add_argument("table", type=Path)
    e.add_argument("--model", type=Path, required=True, help="head checkpoint")
    e.add_argument("--covariance", type=Path, default=None, help="covariance model (default: <model>.cov.json)")
    e.add_argument("--family", action="append", help="evaluate these families only (repeatable)")
    e.add_argument("--report", type=Path, required=True, help="output folder")
    e.add_argument("--title", default=None, help="report title")
    e.set_defaults(func=run_eval)
    u = cmd.add_parser("fusion", help="ATE of full-pose fusion on rendered streams: fixed sigma vs inlier-count "
                                      "sigmas vs GeoCond covariances, at equal coverage")
    u.add_argument("--model", type=Path, required=True, help="head checkpoint")
    u.add_argument("--covariance", type=Path, default=None, help="covariance model (default: <model>.cov.json)")
    u.add_argument("--family", default="outdoor", help="rendered scene family of the streams")
    u.add_argument("--backbone", default=None,
                   help="registered backbone of the streams (default: classical-silent; classical for scene folders)")
    u.add_argument("--streams", type=int, default=6, help="test streams (seeds SEED .. SEED+N-1)")
    u.add_argument("--val-streams", type=int, default=3, help="validation streams for the equal-coverage scales "
                                                              "(seeds SEED+1000 ..)")
    u.add_argument("--frames", type=int, default=16, help="frames per stream")
    u.add_argument("--seed", type=int, default=500, help="seed of the first test stream")
    u.add_argument("--robust", default="gnc", choices=["none", "gnc"], help="robust Pose3 graph (gnc) or none")
    u.add_argument("--refine", action="store_true", help="refine the tuples with a REFINE edge as the predictor does "
                                                         "(fused poses: the refined ones; their covariance BA's own "
                                                         "where the covariance file has ba_scales)")
    u.add_argument("--half-samples", type=int, default=None,
                   help="with --refine: halves of the refined edges' half-sample variances (default: the "
                        "predictor's half_samples, geocond_core.control.half_samples.HALF_SAMPLES; for comparison)")
    u.add_argument("--independent-edges", action="store_true",
                   help="fuse every edge as an independent measurement (without the per-tuple covariance factor "
                        "E / (n - 1) of geocond_core.control.fusion.tuple_inflation; for comparison)")
    u.add_argument("--one-per-pair", action="store_true",
                   help="fuse only the lowest-u estimate of a pair that several tuples estimate (the pose_graph "
                        "node's rotation-mode rule; its full mode fuses them all, as the default here; for comparison)")
    u.add_argument("--gnc-prior", action="store_true",
                   help="GeoCond's GNC thresholds per edge from its failure probability (the log odds; "
                        "geocond_core.control.gnc.inlier_thresholds), the baselines' one threshold for all; for comparison")
    u.add_argument("--val-folder", type=Path, action="append", default=[],
                   help="a scene folder (real photos in file order) as a validation stream instead of rendered "
                        "ones (repeatable; with --test-folder)")
    u.add_argument("--test-folder", type=Path, action="append", default=[],
                   help="a scene folder as a test stream (repeatable; with --val-folder)")
    u.add_argument("--report", type=Path, required=True, help="output folder")
    u.set_defaults(func=run_fusion)
    p.set_defaults(func=lambda args: p.print_help() or 0)


def _table(path: Path, families: list[str] | None):
    from geocond_core.pairtable import load_table

    t = load_table(path)
    if families:
        t = t.select(np.isin(t["family"], families))
    if len(t) == 0:
        raise SystemExit(f"geocond covariance: no rows in {path} for families {families}")
    return t


def run_fit(args: argparse.Namespace) -> int:
    from geocond_core.control.covariance import BA_SOURCES, load_covariance_model, save_covariance_model, sidecar_path
    from geocond_core.control.covariance_fit import fit_ba_scales, fit_covariance_model, table_errors
    from geocond_core.learn.head import load_checkpoint

    head = load_checkpoint(args.model)
    t = _table(args.table, args.family)
    argv = sys.argv[sys.argv.index("fit") + 1:] if "fit" in sys.argv else []
    command = "geocond covariance fit " + " ".join(shlex.quote(a) for a in argv)
    out = args.out or sidecar_path(args.model)
    column = BA_SOURCES[args.ba_source]
    if args.ba_only:
        if column not in t.columns:
            raise SystemExit(f"geocond covariance fit --ba-only: {args.table} has no {column} column "
                             f"(--ba-source {args.ba_source}; rebuild the table)")
        old = load_covariance_model(out, head.model_id)
        val = t.split("val")
        te = table_errors(val, head, ba_source=args.ba_source)
        model = replace(old, ba_scales=fit_ba_scales(te, ~np.asarray(val["lost"], bool)), ba_source=args.ba_source,
                        data={**old.data, "ba_command": command})
    else:
        model = fit_covariance_model(t.split("train"), t.split("val"), head, seed=args.seed, hidden=args.hidden,
                                     ba_source=args.ba_source)
        model.data["command"] = command  # type: ignore[index]
    save_covariance_model(model, out)
    print(f"covariance model {out}: calibration scales {model.scales}, BA scales ({model.ba_source}) {model.ba_scales}, "
          f"{model.data.get('train_pairs')} training pairs, {model.data.get('val_trusted')} trusted validation pairs")
    return 0


def run_eval(args: argparse.Namespace) -> int:
    from geocond_core.control.covariance import load_head_and_covariance
    from geocond_core.evaluation.covariance_consistency import covariance_consistency
    from geocond_core.reports.covariance import write_covariance_report

    head, cov_model = load_head_and_covariance(args.model, args.covariance)
    t = _table(args.table, args.family)
    res = covariance_consistency(t, head, cov_model)
    learned = covariance_consistency(t, head, replace(cov_model, ba_scales=None)) if cov_model.ba_scales else None
    argv = sys.argv[sys.argv.index("eval") + 1:] if "eval" in sys.argv else []
    write_covariance_report(args.report, res, head.model_id, dict(cov_model.scales),
                            args.title or f"Edge covariance: {args.table.name}",
                            "geocond covariance eval " + " ".join(shlex.quote(a) for a in argv), cov_model.ba_scales,
                            learned_only=learned, ba_source=cov_model.ba_source)
    for split, r in res.items():
        a = r["all"]
        if a["n"]:
            print(f"{split}: n={a['n']} rotation NEES median {a['rotation']['nees_median']:.2f} coverage95 "
                  f"{a['rotation']['coverage95']:.3f} | direction NEES median {a['direction']['nees_median']:.2f} "
                  f"coverage95 {a['direction']['coverage95']:.3f}")
    print(f"report {args.report / 'report.md'}")
    return 0


def run_fusion(args: argparse.Namespace) -> int:
    from geocond_core.control.covariance import load_head_and_covariance
    from geocond_core.experiments.fusion import WINDOW, ate_comparison, folder_edges, stream_edges
    from geocond_core.reports.covariance import write_fusion_report

    if bool(args.val_folder) != bool(args.test_folder):
        raise SystemExit("geocond covariance fusion: --val-folder and --test-folder go together")
    for name, value, least in (("--streams", args.streams, 1), ("--val-streams", args.val_streams, 1),
                               ("--frames", args.frames, WINDOW)):  # the rendered streams' (scene folders: theirs)
        if value < least and not args.test_folder:  # no stream, no equal-coverage scale or no window
            raise SystemExit(f"geocond covariance fusion: {name} must be at least {least}, got {value}")
    if args.half_samples is not None:
        from geocond_core.control.half_samples import MIN_HALF_SAMPLES

        if not args.refine or args.half_samples < MIN_HALF_SAMPLES:
            raise SystemExit(f"geocond covariance fusion: --half-samples goes with --refine and needs at least "
                             f"{MIN_HALF_SAMPLES}, got {args.half_samples}")
    folders = bool(args.test_folder)
    missing = [str(p) for p in [*args.val_folder, *args.test_folder] if not (p / "scene.json").is_file()]
    if missing:  # before any backbone pass: a typo in the last folder would otherwise cost the whole run
        raise SystemExit(f"geocond covariance fusion: not a scene folder (no scene.json): {', '.join(missing)}")
    backbone = args.backbone or ("classical" if folders else "classical-silent")
    head, cov_model = load_head_and_covariance(args.model, args.covariance)

    def streams(sources: list) -> list:
        out = []
        for src in sources:
            if folders:
                out.append(folder_edges(src, head, cov_model, backbone=backbone, refine=args.refine,
                                        half_samples=args.half_samples))
            else:
                out.append(stream_edges(args.family, src, head, cov_model, n_frames=args.frames, backbone=backbone,
                                        refine=args.refine, half_samples=args.half_samples))
            print(f"stream {src}: {len(out[-1]['u'])} edges", file=sys.stderr, flush=True)
        return out

    if folders:
        val_src, test_src = list(args.val_folder), list(args.test_folder)
        title = f"Full-pose fusion on real scenes ({backbone}): " + ", ".join(p.name for p in test_src)
        frames = "all their"
    else:
        val_src = list(range(args.seed + 1000, args.seed + 1000 + args.val_streams))
        test_src = list(range(args.seed, args.seed + args.streams))
        title, frames = f"Full-pose fusion on rendered {args.family} streams ({backbone})", args.frames
    val, test = streams(val_src), streams(test_src)
    res = {m: ate_comparison(test, val, robust=args.robust, mode=m, tuple_correlation=not args.independent_edges,
                             one_per_pair=args.one_per_pair, gnc_prior=args.gnc_prior) for m in ("sfm", "full")}
    for r in res.values():
        for row, src in zip(r["streams"], test_src):
            row["name"] = src.name if folders else f"seed {src}"
    argv = sys.argv[sys.argv.index("fusion") + 1:] if "fusion" in sys.argv else []
    lines = write_fusion_report(args.report, res, title,
                                "geocond covariance fusion " + " ".join(shlex.quote(str(a)) for a in argv),
                                streams=len(test_src), frames=frames, val_streams=len(val_src))
    print("\n".join(lines[-(len(res['full']['streams']) + 6 + len(res)):]))
    return 0
