"""``geocond control {posegraph,calibration,curation,capture,streaming}``: reliability as a control signal.

Every subcommand loads a head (``--model``) and the in-domain table (``--table``, restricted to
``--table-family``, by default the families the head was trained on) whose ``val`` split is the
calibration split of the Platt scalers (:func:`geocond_core.experiments.curation.fit_failure_calibration`),
runs one experiment of the paper's Sec. 4.5 / appendix and writes ``report.md``,
``metrics.json`` and a PNG into ``--report``:

* ``posegraph``: rotation averaging of independent pairwise edges over rendered view sets
  (:mod:`geocond_core.experiments.viewsets`);
* ``posegraph-streams``: rotation averaging of the edges the predictor publishes for streams of
  overlapping 5-frame tuples (stride 2), fused as the ``pose_graph`` node fuses them, per
  ``--backbone`` (:mod:`geocond_core.experiments.tuple_streams`; no table: the predictor's own policy and the
  checkpoint's calibration);
* ``calibration``: ECE / Brier / AUROC of P(e > tau), native vs GeoCond, in domain (the
  table's test split) and OOD (``--ood-table`` rows of ``--ood-family``);
* ``curation``: split-conformal pseudo-label curation on the OOD rows (or the in-domain test
  split without ``--ood-family``) (:mod:`geocond_core.experiments.curation`);
* ``capture``: adaptive capture on rendered sequences (:mod:`geocond_core.experiments.capture`);
* ``streaming``: bounded-buffer eviction policies on rendered streams (:mod:`geocond_core.experiments.streaming`).
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import numpy as np

from geocond_core.cli.eval import DEFAULT_MODEL

SUBCOMMANDS = ("posegraph", "posegraph-streams", "calibration", "curation", "capture", "streaming")


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", type=Path, default=DEFAULT_MODEL, help=f"head checkpoint (default {DEFAULT_MODEL.name})")
    p.add_argument("--table", type=Path, required=True,
                   help="in-domain pair table; its val split calibrates P(e > tau) for native and GeoCond")
    p.add_argument("--table-family", action="append",
                   help="use these families of --table (repeatable; default: the head's training families)")
    p.add_argument("--tau", type=float, default=None, help="failure threshold in degrees (default: the checkpoint's, else 30)")
    p.add_argument("--seed", type=int, default=0, help="seed of the experiment's random draws")
    p.add_argument("--report", type=Path, required=True, help="output folder")
    p.add_argument("--title", default=None, help="report title (default: one naming the experiment)")


def _render(p: argparse.ArgumentParser, default_family: str = "outdoor") -> None:
    p.add_argument("--family", default=default_family, help=f"rendered scene family (default {default_family})")
    p.add_argument("--trajectory", default="mixed", help="trajectory regime of the rendered scenes (default mixed)")
    p.add_argument("--width", type=int, default=320, help="rendered image width in pixels")
    p.add_argument("--height", type=int, default=240, help="rendered image height in pixels")
    p.add_argument("--workers", type=int, default=1, help="parallel processes for rendering and backbone passes")


def _ood(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ood-table", type=Path, help="table holding the OOD rows (default: --table)")
    p.add_argument("--ood-family", action="append", help="OOD family of --ood-table, all splits (repeatable)")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("control", help="reliability as a control signal: pose graphs, calibration, curation, capture, "
                                       "streaming",
                       description="Experiments of the paper's Sec. 4.5 and appendix. Each calibrates P(e > tau) "
                                   "on the val split of --table and writes report.md, metrics.json and a PNG "
                                   "into --report.")
    csub = p.add_subparsers(dest="control_command", metavar="EXPERIMENT", required=True)

    pg = csub.add_parser("posegraph", help="rotation averaging of independent pairwise edges over view sets")
    _common(pg)
    _render(pg)
    pg.add_argument("--sets", type=int, default=80, help="view sets (default 80)")
    pg.add_argument("--views", type=int, default=6, help="frames per view set N (default 6)")
    pg.add_argument("--frames", type=int, default=12, help="trajectory poses the N views are drawn from (default 12)")
    pg.add_argument("--features", choices=("pair", "set"), default="pair",
                    help="head inputs from 2-frame passes per pair (default) or from one pass over the set")
    pg.add_argument("--gamma", type=float, default=None,
                    help="GeoCond weight w = exp(-gamma u) (default: the Platt slope = calibrated odds)")
    pg.add_argument("--gnc-threshold", type=float, default=20.0, help="GNC-TLS inlier threshold, degrees")
    pg.add_argument("--boot", type=int, default=1000, help="bootstrap resamples (default 1000)")
    pg.add_argument("--min-inliers", type=int, default=None,
                    help="two-view acceptance threshold of the classical backbone (default: its own, 15)")
    pg.add_argument("--backbone", default="classical", choices=("classical", "classical-silent"),
                    help="registry backbone of the two-view passes")
    pg.set_defaults(func=run_posegraph)

    ps = csub.add_parser("posegraph-streams", help="rotation averaging of overlapping-tuple streams as the nodes run it")
    ps.add_argument("--model", type=Path, default=DEFAULT_MODEL, help=f"head checkpoint (default {DEFAULT_MODEL.name})")
    ps.add_argument("--backbone", action="append",
                    help="registry backbone(s) (repeatable; default: classical-silent and classical)")
    ps.add_argument("--family", default="outdoor", help="rendered scene family")
    ps.add_argument("--trajectory", default="mixed", help="trajectory regime of the rendered streams")
    ps.add_argument("--streams", type=int, default=12, help="camera streams (default 12)")
    ps.add_argument("--frames", type=int, default=15, help="frames per stream (default 15: 6 tuples)")
    ps.add_argument("--width", type=int, default=320, help="rendered image width (pixels)")
    ps.add_argument("--height", type=int, default=240, help="rendered image height (pixels)")
    ps.add_argument("--gnc-threshold", type=float, default=20.0, help="GNC-TLS inlier threshold, degrees")
    ps.add_argument("--boot", type=int, default=1000, help="bootstrap resamples over streams (default 1000)")
    ps.add_argument("--workers", type=int, default=1, help="parallel processes, one stream each")
    ps.add_argument("--seed", type=int, default=0, help="seed of the streams' scenes and of the bootstrap")
    ps.add_argument("--report", type=Path, required=True, help="output folder")
    ps.add_argument("--title", default=None, help="report title")
    ps.add_argument("--cache", type=Path, default=None,
                    help="folder for the streams' edges (one pickle per backbone; reused when config and model match)")
    ps.set_defaults(func=run_posegraph_streams)

    ca = csub.add_parser("calibration", help="ECE / Brier / AUROC of P(e > tau), native vs GeoCond, in domain and OOD")
    _common(ca)
    _ood(ca)
    ca.add_argument("--bins", type=int, default=15, help="ECE bins (default 15)")
    ca.set_defaults(func=run_calibration)

    cu = csub.add_parser("curation", help="split-conformal pseudo-label curation: yield and realised risk")
    _common(cu)
    _ood(cu)
    cu.add_argument("--alpha", type=float, action="append", help="target catastrophic rates (default 0.05 0.1 0.2)")
    cu.add_argument("--delta", type=float, default=0.05, help="risk-guarantee failure probability (default 0.05)")
    cu.add_argument("--trials", type=int, default=20, help="random scene splits (default 20)")
    cu.add_argument("--cal-fraction", type=float, default=0.5, help="fraction of scenes for the threshold (default 0.5)")
    cu.set_defaults(func=run_curation)

    cp = csub.add_parser("capture", help="adaptive capture: frames needed to match the all-frames accuracy")
    _common(cp)
    _render(cp)
    cp.add_argument("--sequences", type=int, default=80, help="capture sequences (default 80)")
    cp.add_argument("--frames", type=int, default=8, help="frames per sequence (default 8)")
    cp.add_argument("--alpha", type=float, default=0.1, help="allowed non-match rate of the stop rule (default 0.1)")
    cp.add_argument("--delta", type=float, default=0.05, help="risk-guarantee failure probability")
    cp.add_argument("--aggregate", choices=("mean", "max"), default="mean",
                    help="how a set's failure probabilities combine into its stopping score")
    cp.add_argument("--trials", type=int, default=20, help="random scene splits")
    cp.set_defaults(func=run_capture)

    st = csub.add_parser("streaming", help="bounded frame buffer: eviction policies at 50/70/90%% discard")
    _common(st)
    _render(st)
    st.add_argument("--streams", type=int, default=16, help="streams (default 16)")
    st.add_argument("--frames", type=int, default=20, help="frames per stream (default 20)")
    st.set_defaults(func=run_streaming)


# --------------------------------------------------------------------------- helpers
def _say(msg: str) -> None:
    print(msg, file=sys.stderr)


def _command() -> str:
    argv = sys.argv[sys.argv.index("control") + 1:] if "control" in sys.argv else []
    return "geocond control " + " ".join(shlex.quote(a) for a in argv) if argv else ""


def _load(args: argparse.Namespace):
    from geocond_core.experiments.curation import fit_failure_calibration
    from geocond_core.learn.head import load_checkpoint
    from geocond_core.pairtable import load_table

    model = load_checkpoint(args.model)
    table = load_table(args.table)
    fams = args.table_family or list(model.data.get("families", []) or [])
    if fams:
        table = table.select(np.isin(table["family"], fams))
        table = type(table)(table.columns, dict(table.meta, families=sorted(fams)))
        if len(table) == 0:
            raise SystemExit(f"geocond control: no rows of families {fams} in {args.table}")
    try:
        cal = fit_failure_calibration(model, table, args.tau)
    except ValueError as exc:
        raise SystemExit(f"geocond control: cannot calibrate on {args.table} ({exc})") from exc
    _say(f"calibration (tau {cal.tau_deg:g} deg): geocond from {cal.source['geocond']}; native from {cal.source['native']}"
         + (f"; table families {fams}" if fams else ""))
    return model, table, cal


def _ood_rows(args: argparse.Namespace, table, model):
    from geocond_core.pairtable import load_table

    if not args.ood_family:
        return None
    src = load_table(args.ood_table) if args.ood_table else load_table(args.table)
    rows = src.select(np.isin(src["family"], args.ood_family))
    if len(rows) == 0:
        raise SystemExit(f"geocond control: no rows of families {args.ood_family} in {args.ood_table or args.table}")
    trained = set(model.data.get("families", []) or [])
    if trained & set(args.ood_family):
        _say(f"warning: OOD families {sorted(trained & set(args.ood_family))} are among the head's training families")
    return rows


# --------------------------------------------------------------------------- runners
def run_posegraph(args: argparse.Namespace) -> int:
    from geocond_core.experiments.viewsets import ViewSetConfig, posegraph_experiment
    from geocond_core.reports.viewsets import write_posegraph_report

    model, _, cal = _load(args)
    cfg = ViewSetConfig(family=args.family, n_sets=args.sets, n_views=args.views, frames_per_scene=args.frames,
                        trajectory=args.trajectory, width=args.width, height=args.height, seed=args.seed,
                        features=args.features, gamma=args.gamma, gnc_threshold_deg=args.gnc_threshold,
                        n_boot=args.boot, min_inliers=args.min_inliers, backbone=args.backbone)
    res = posegraph_experiment(model, cal, cfg, workers=args.workers, progress=_say)
    paths = write_posegraph_report(args.report, res, args.title or f"Pose-graph fusion ({args.family})", _command())
    m = res["methods"]
    print(f"{res['n_sets']} view sets: median rotation error uniform {m['uniform']['median']:.2f}, native "
          f"{m['native']['median']:.2f}, geocond {m['geocond']['median']:.2f}, tree {m['geocond_tree']['median']:.2f}, "
          f"gnc {m['gnc']['median']:.2f}, gnc+geocond {m['gnc_geocond']['median']:.2f}, oracle "
          f"{m['oracle']['median']:.2f} deg; report {paths['report']}")
    return 0


def run_posegraph_streams(args: argparse.Namespace) -> int:
    from geocond_core.learn.head import load_checkpoint
    from geocond_core.experiments.tuple_streams import StreamConfig, tuple_stream_experiment
    from geocond_core.reports.tuple_streams import write_tuple_stream_report

    model = load_checkpoint(args.model)
    results = {}
    for bb in args.backbone or ["classical-silent", "classical"]:
        cfg = StreamConfig(family=args.family, n_streams=args.streams, frames=args.frames, trajectory=args.trajectory,
                           width=args.width, height=args.height, seed=args.seed, backbone=bb,
                           gnc_threshold_deg=args.gnc_threshold, n_boot=args.boot)
        res = results[bb] = tuple_stream_experiment(model, cfg, workers=args.workers, progress=_say,
                                                    cache=args.cache / f"{bb}.pkl" if args.cache else None)
        m, q = res["methods"], res["geocond_over_best_baseline"]
        print(f"{bb}: {res['n_frames']} frames, median rotation error (coverage within 5 deg) "
              + ", ".join(f"{k} {v['median']:.2f} ({100 * v['within_5']:.0f}%)" for k, v in m.items())
              + f"; GeoCond / best baseline {q['ratio']:.3f} [{q['low']:.3f}, {q['high']:.3f}]")
    paths = write_tuple_stream_report(args.report, results, args.title or
                                      f"Pose-graph fusion of overlapping-tuple streams ({args.family})", _command())
    print(f"report {paths['report']}")
    return 0


def run_calibration(args: argparse.Namespace) -> int:
    from geocond_core.experiments.curation import calibration_table
    from geocond_core.reports.curation import write_calibration_report

    model, table, cal = _load(args)
    evals = {"in-domain": table.split("test")}
    ood = _ood_rows(args, table, model)
    if ood is not None:
        evals["OOD"] = ood
    res = calibration_table(model, table, evals, n_bins=args.bins, calibration=cal)
    paths = write_calibration_report(args.report, res, args.title or "Calibration of P(e > tau)", _command())
    for name, row in res["rows"].items():
        print(f"{name}: " + "; ".join(f"{s} ECE {row[s]['ece']:.3f} Brier {row[s]['brier']:.3f} AUROC {row[s]['auroc']:.3f}"
                                      for s in ("native", "geocond")))
    print(f"report {paths['report']}")
    return 0


def run_curation(args: argparse.Namespace) -> int:
    from geocond_core.experiments.curation import ALPHAS, curation_experiment
    from geocond_core.reports.curation import write_curation_report

    model, table, cal = _load(args)
    ood = _ood_rows(args, table, model)
    rows = ood if ood is not None else table.split("test")
    res = curation_experiment(model, table, rows, alphas=tuple(args.alpha or ALPHAS), n_trials=args.trials,
                              cal_fraction=args.cal_fraction, delta=args.delta, seed=args.seed, calibration=cal)
    paths = write_curation_report(args.report, res, args.title or "Conformal pseudo-label curation", _command())
    for a in res["alphas"]:
        s = res["scores"]
        print(f"alpha {a:g}: yield native {100 * s['native'][str(a)]['yield']:.1f}% (risk {s['native'][str(a)]['risk']:.3f}), "
              f"geocond {100 * s['geocond'][str(a)]['yield']:.1f}% (risk {s['geocond'][str(a)]['risk']:.3f}), "
              f"oracle {100 * s['oracle'][str(a)]['yield']:.1f}%")
    print(f"report {paths['report']}")
    return 0


def run_capture(args: argparse.Namespace) -> int:
    from geocond_core.experiments.capture import CaptureConfig, capture_experiment
    from geocond_core.reports.capture import write_capture_report

    model, _, cal = _load(args)
    cfg = CaptureConfig(family=args.family, n_sequences=args.sequences, max_frames=args.frames,
                        trajectory=args.trajectory, width=args.width, height=args.height, seed=args.seed,
                        alpha=args.alpha, delta=args.delta, aggregate=args.aggregate, n_trials=args.trials)
    res = capture_experiment(model, cal, cfg, workers=args.workers, progress=_say)
    paths = write_capture_report(args.report, res, args.title or f"Adaptive capture ({args.family})", _command())
    for slack, r in res["results"].items():
        print(f"slack {slack}: " + ", ".join(f"{p} {v['frames']:.2f} frames ({100 * v['match_rate']:.0f}% match)"
                                             for p, v in r.items()))
    print(f"report {paths['report']}")
    return 0


def run_streaming(args: argparse.Namespace) -> int:
    from geocond_core.experiments.streaming import StreamingConfig, streaming_experiment
    from geocond_core.reports.streaming import write_streaming_report

    model, _, cal = _load(args)
    cfg = StreamingConfig(family=args.family, n_streams=args.streams, stream_length=args.frames,
                          trajectory=args.trajectory, width=args.width, height=args.height, seed=args.seed)
    res = streaming_experiment(model, cal, cfg, workers=args.workers, progress=_say)
    paths = write_streaming_report(args.report, res, args.title or f"Streaming frame reduction ({args.family})",
                                   _command())
    for pol, row in res["policies"].items():
        print(f"{pol}: " + ", ".join(f"{float(d) * 100:.0f}% {v['median_err']:.1f} ({v['gap']:.2f})" for d, v in row.items()))
    print(f"report {paths['report']}")
    return 0
