"""``geocond eval DATA --model MODEL --report DIR``: the paper's tables for a table or a scene folder.

Other kinds of DATA come from packages outside the core through the ``geocond.eval_sources``
entry-point group: an object with ``accepts(path) -> bool`` and ``run(args) -> int`` (e.g.
``geocond_ros`` evaluates MCAP bags), so the core never imports ROS.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from importlib.metadata import entry_points
from typing import TYPE_CHECKING

from geocond_core.errors import InputError
from geocond_core.executors import add_executor_arguments, executor_from_args
from geocond_core.learn.config import DEFAULT_MODEL

if TYPE_CHECKING:  # the parsers load no model code (geocond --help); the commands import what they run
    from geocond_core.pairtable import PairTable

#: Fewest pairs an evaluation ranks (AUSE and Spearman are undefined below).
MIN_PAIRS = 2


def register(sub: argparse._SubParsersAction) -> None:
    register_eval(sub)
    register_law(sub)


def register_eval(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="evaluate GeoCond and the baselines offline",
                       description="Evaluate on DATA: a pair table folder (from `geocond dataset build`) or a scene "
                                   "folder in the user dataset format (runs the backbone, BA and teachers). Writes "
                                   "report.md, metrics.json and PNG plots into --report.")
    p.add_argument("data", type=Path, help="pair table folder, scene folder (scene.json) or MCAP bag")
    p.add_argument("--model", type=Path, default=DEFAULT_MODEL, help=f"checkpoint (default: the shipped {DEFAULT_MODEL.name})")
    p.add_argument("--backbone", default="classical", choices=_backbone_choices(),
                   help="backbone run on scene folders ('sift' is the classical one)")
    p.add_argument("--weights", default=None, help="the backbone's checkpoint, for backbones that need one")
    p.add_argument("--baselines", type=_baseline_list, default=None, metavar="NAME,...",
                   help="training-free baselines to report, of native, parallax, inlier, orbit, cycle. Default: "
                        "all for a pair table; the single-pass ones for a scene folder (native, parallax, inlier, "
                        "and cycle for the classical backbone); orbit costs K + 1 backbone passes per tuple, "
                        "cycle one pass per pair for other backbones")
    p.add_argument("--permutations", type=int, default=6, help="K of the orbit baseline on scene folders")
    p.add_argument("--report", type=Path, required=True, help="output folder")
    p.add_argument("--split", default="test", choices=["train", "val", "test", "all"],
                   help="rows of a table to evaluate (default test)")
    p.add_argument("--family", action="append", help="evaluate these families only (repeatable)")
    p.add_argument("--train-table", type=Path,
                   help="table whose train/val splits train the learned baselines (nll, ensemble, mcdropout, gt_head, orbit_head)")
    p.add_argument("--train-family", action="append",
                   help="train the learned baselines and ablation heads on these families only (repeatable); "
                        "use the checkpoint's training families for a fair comparison")
    p.add_argument("--ablation", action="store_true", help="per-feature ablation (needs --train-table)")
    p.add_argument("--seeds", type=int, default=5, help="seeds of the ablation (default 5)")
    p.add_argument("--learning-curve", type=_counts, default=(), metavar="N,N,...",
                   help="learning curve: retrain on N training scenes of --train-table (seeds 0-2, fewer with --seeds)")
    p.add_argument("--boot", type=int, default=1000,
                   help="scene-bootstrap replicates of the 95%% intervals (default 1000; 0: no intervals)")
    p.add_argument("--posegraph", action="store_true",
                   help="also run the pose-graph experiment (view sets rendered from --posegraph-family; "
                        "the same as `geocond control posegraph`), report in REPORT/posegraph")
    p.add_argument("--posegraph-family", default="outdoor", help="scene family of the view sets (default outdoor)")
    p.add_argument("--posegraph-sets", type=int, default=80, help="view sets of N = 6 frames (default 80)")
    p.add_argument("--posegraph-tau", type=float, default=None,
                   help="failure threshold (deg) of the weights' calibration (default: the checkpoint's)")
    p.add_argument("--max-epochs", type=int, default=400, help="epochs at most of the retrained baseline heads")
    p.add_argument("--tuple-size", type=int, default=5, help="S for scene folders without tuples")
    add_executor_arguments(p, workers=1, what="tuple")  # scene folders: the backbone, BA and teachers per tuple
    p.add_argument("--refinement", default="gated", choices=["off", "gated", "always"],
                   help="bags: bundle adjustment policy, as the predictor's parameter (default gated)")
    p.add_argument("--title", default=None, help="report title (default: one naming DATA and the split)")
    p.add_argument("--quiet", action="store_true",
                   help="no progress bar on scene folders (there is none without a terminal either)")
    p.set_defaults(func=run)


def _backbone_choices() -> list[str]:
    from geocond_core.backbones import backbone_names

    return [*backbone_names(), "sift"]


def _baseline_list(text: str) -> tuple[str, ...]:
    from geocond_core.evaluation.evaluate import SELECTABLE_BASELINES

    names = tuple(x.strip() for x in text.split(",") if x.strip())
    bad = [n for n in names if n not in SELECTABLE_BASELINES]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"expected comma-separated names of {', '.join(SELECTABLE_BASELINES)}, "
                                         f"got {text!r}")
    return names


def folder_baselines(args: argparse.Namespace) -> tuple[str, ...]:
    """The baselines computed on a scene folder: ``--baselines``, else the single-pass ones."""
    if args.baselines is not None:
        return tuple(args.baselines)
    classical = args.backbone in ("classical", "sift")
    return ("native", "parallax", "inlier") + (("cycle",) if classical else ())


def _counts(text: str) -> tuple[int, ...]:
    try:
        counts = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated scene counts, got {text!r}") from None
    if any(c < 1 for c in counts):
        raise argparse.ArgumentTypeError(f"scene counts must be positive, got {text!r}")
    return counts


def _load_data(args: argparse.Namespace) -> PairTable:
    import numpy as np

    from geocond_core.pairtable import load_table

    if (args.data / "meta.json").is_file():
        table = load_table(args.data)
        if args.split != "all":
            table = table.split(args.split)
    elif (args.data / "scene.json").is_file():
        from geocond_core.data.scene_folder import load_scene_folder
        from geocond_core.data.table_builder import scene_folder_table

        from geocond_core.backbones import make_backbone

        folder = load_scene_folder(args.data)
        n_pairs = sum(len(t) * (len(t) - 1) // 2 for t in folder.tuples(args.tuple_size))
        if n_pairs < MIN_PAIRS:  # before the backbone runs and before any report is written
            raise SystemExit(f"geocond eval: {args.data} gives {n_pairs} pair(s); ranking metrics (AUSE, Spearman) "
                             f"need at least {MIN_PAIRS} pairs (more frames per tuple, or more tuples)")
        chosen = folder_baselines(args)
        backbone = make_backbone("classical" if args.backbone == "sift" else args.backbone, args.weights)
        try:
            executor = executor_from_args(args)
        except ValueError as exc:
            raise SystemExit(f"geocond eval: {exc}") from None
        with executor:
            table = scene_folder_table(folder, tuple_size=args.tuple_size, executor=executor, backbone=backbone,
                                       orbit_permutations=args.permutations if "orbit" in chosen else 0,
                                       cycle="cycle" in chosen, progress=not args.quiet and sys.stderr.isatty())
    else:
        raise SystemExit(f"geocond eval: {args.data} is neither a pair table (meta.json) nor a scene folder (scene.json)")
    if args.family:
        table = table.select(np.isin(table["family"], args.family))
    if len(table) < MIN_PAIRS:
        raise SystemExit(f"geocond eval: {len(table)} pair(s) to evaluate in {args.data} (split {args.split}, family "
                         f"{args.family}); ranking metrics need at least {MIN_PAIRS}")
    return table


def run(args: argparse.Namespace) -> int:
    unavailable = []
    for ep in entry_points(group="geocond.eval_sources"):
        try:
            source = ep.load()
        except Exception as exc:  # e.g. geocond_ros without ROS: tables and scene folders still work
            unavailable.append(f"{ep.value} ({type(exc).__name__}: {exc})")
            continue
        if source.accepts(args.data):
            return int(source.run(args))
    if unavailable and not (args.data / "meta.json").is_file() and not (args.data / "scene.json").is_file():
        raise InputError(f"{args.data}: not a pair table or scene folder, and the evaluation sources for other data "
                         f"could not be loaded: {'; '.join(unavailable)}")
    import numpy as np

    from geocond_core.evaluation.evaluate import evaluate
    from geocond_core.learn.head import load_checkpoint
    from geocond_core.pairtable import load_table
    from geocond_core.reports.evaluation import write_report

    model = load_checkpoint(args.model)
    table = _load_data(args)
    train = load_table(args.train_table) if args.train_table else None
    if train is not None and args.train_family:
        train = train.select(np.isin(train["family"], args.train_family))
    kept = args.baselines if (args.data / "meta.json").is_file() else folder_baselines(args)
    metrics = evaluate(table, model, train_table=train, ablation=args.ablation, baselines_kept=kept,
                       ablation_seeds=tuple(range(args.seeds)), max_epochs=args.max_epochs, n_boot=args.boot,
                       curve_scenes=args.learning_curve,
                       progress=lambda msg: print(msg, file=sys.stderr))
    argv = sys.argv[sys.argv.index("eval") + 1:] if "eval" in sys.argv else []
    command = "geocond eval " + " ".join(shlex.quote(a) for a in argv) if argv else ""
    title = args.title or f"GeoCond evaluation: {args.data.name} ({args.split})"
    paths = write_report(args.report, metrics, table, title, command=command)
    if args.posegraph:
        if train is None and not (args.data / "meta.json").is_file():
            raise SystemExit("geocond eval --posegraph: needs a pair table (or --train-table) for the calibration")
        cal_table = train if train is not None else load_table(args.data)
        fams = list(model.data.get("families", []) or [])
        if fams:
            cal_table = cal_table.select(np.isin(cal_table["family"], fams))
        _run_posegraph(args, model, cal_table, paths)
    a = metrics["ause"]
    print(f"{metrics['n_pairs']} pairs: AUSE geocond {a.get('geocond', float('nan')):.3f}, native {a.get('native', float('nan')):.3f}, "
          f"orbit {a.get('orbit', float('nan')):.3f}; AUC@30 ff {metrics['auc']['ff']['30']:.1f} "
          f"ba {metrics['auc']['ba']['30']:.1f} gate {metrics['auc']['gate']['30']:.1f}; report {paths['report']}")
    return 0


def _run_posegraph(args: argparse.Namespace, model, cal_table: PairTable, paths: dict) -> None:
    """The view-set pose-graph experiment (geocond_core.experiments.viewsets); the native score's Platt scaling is
    fitted on ``cal_table``'s val split (the model's own calibration is used for GeoCond)."""
    import json

    from geocond_core.experiments.curation import fit_failure_calibration
    from geocond_core.experiments.viewsets import ViewSetConfig, posegraph_experiment
    from geocond_core.reports.viewsets import write_posegraph_report

    cal = fit_failure_calibration(model, cal_table, args.posegraph_tau)
    res = posegraph_experiment(model, cal, ViewSetConfig(family=args.posegraph_family, n_sets=args.posegraph_sets),
                               workers=2, progress=lambda msg: print(msg, file=sys.stderr))
    pg = write_posegraph_report(args.report / "posegraph", res, f"Pose-graph fusion ({args.posegraph_family})",
                                "geocond eval ... --posegraph")
    metrics = json.loads(paths["metrics"].read_text())
    metrics["posegraph"] = {k: v["median"] for k, v in res["methods"].items()}
    paths["metrics"].write_text(json.dumps(metrics, indent=2, sort_keys=True) + "\n")
    with open(paths["report"], "a") as f:
        f.write(f"\n## Pose-graph fusion\n\nMedian global rotation error (deg) over {res['n_sets']} view sets: "
                + ", ".join(f"{k} {v['median']:.3f}" for k, v in res["methods"].items())
                + f". Details: [posegraph/{pg['report'].name}](posegraph/{pg['report'].name}).\n")


def register_law(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("law", help="the conditioning law (paper Table 1) of a pair table",
                       description="Median pose error at low vs high ground-truth parallax and AUSE of GeoCond vs "
                                   "native confidence, per scene family, as a Markdown table.")
    p.add_argument("table", type=Path, help="pair table folder")
    p.add_argument("--model", type=Path, default=DEFAULT_MODEL, help="head checkpoint")
    p.add_argument("--split", default="all", choices=["train", "val", "test", "all"], help="rows of the table")
    p.set_defaults(func=run_law)


def run_law(args: argparse.Namespace) -> int:
    from geocond_core.evaluation.evaluate import HIGH_PARALLAX_DEG, LOW_PARALLAX_DEG, conditioning_law
    from geocond_core.learn.head import load_checkpoint
    from geocond_core.pairtable import load_table

    table = load_table(args.table)
    if args.split != "all":
        table = table.split(args.split)
    rows = conditioning_law(table, load_checkpoint(args.model))
    print(f"| family | n | err low par. (< {LOW_PARALLAX_DEG:g} deg) | err high par. (>= {HIGH_PARALLAX_DEG:g} deg) "
          "| GeoCond AUSE | native AUSE |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['family']} | {r['n']} | {r['err_low']:.1f} (n={r['n_low']}) | {r['err_high']:.1f} (n={r['n_high']}) "
              f"| {r['ause_geocond']:.3f} | {r['ause_native']:.3f} |")
    return 0
