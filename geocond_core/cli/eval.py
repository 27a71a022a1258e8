"""``geocond eval DATA --model MODEL --report DIR``: the paper's tables for a table or a scene folder."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import numpy as np

from geocond_core.evaluate import evaluate, write_report
from geocond_core.head import load_checkpoint
from geocond_core.pairtable import PairTable, load_table

DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "models" / "geocond_indoor.pt"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="evaluate GeoCond and the baselines offline",
                       description="Evaluate on DATA: a pair table folder (from `geocond dataset build`) or a scene "
                                   "folder in the user dataset format (runs the backbone, BA and teachers). Writes "
                                   "report.md, metrics.json and PNG plots into --report.")
    p.add_argument("data", type=Path, help="pair table folder or scene folder (scene.json)")
    p.add_argument("--model", type=Path, default=DEFAULT_MODEL, help=f"checkpoint (default: the shipped {DEFAULT_MODEL.name})")
    p.add_argument("--backbone", default="sift", choices=["sift"], help="backbone for scene folders")
    p.add_argument("--report", type=Path, required=True, help="output folder")
    p.add_argument("--split", default="test", choices=["train", "val", "test", "all"],
                   help="rows of a table to evaluate (default test)")
    p.add_argument("--family", action="append", help="evaluate these families only (repeatable)")
    p.add_argument("--train-table", type=Path,
                   help="table whose train/val splits train the learned baselines (nll, ensemble, mcdropout, gt_head)")
    p.add_argument("--ablation", action="store_true", help="per-feature ablation (needs --train-table)")
    p.add_argument("--seeds", type=int, default=5, help="seeds of the ablation (default 5)")
    p.add_argument("--max-epochs", type=int, default=400)
    p.add_argument("--tuple-size", type=int, default=5, help="S for scene folders without tuples")
    p.add_argument("--title", default=None)
    p.set_defaults(func=run)


def _load_data(args: argparse.Namespace) -> PairTable:
    if (args.data / "meta.json").is_file():
        table = load_table(args.data)
        if args.split != "all":
            table = table.split(args.split)
    elif (args.data / "scene.json").is_file():
        from geocond_core.scene_folder import load_scene_folder
        from geocond_core.table_builder import scene_folder_table

        table = scene_folder_table(load_scene_folder(args.data), tuple_size=args.tuple_size)
    else:
        raise SystemExit(f"geocond eval: {args.data} is neither a pair table (meta.json) nor a scene folder (scene.json)")
    if args.family:
        table = table.select(np.isin(table["family"], args.family))
    if len(table) == 0:
        raise SystemExit(f"geocond eval: no rows to evaluate in {args.data} (split {args.split}, family {args.family})")
    return table


def run(args: argparse.Namespace) -> int:
    model = load_checkpoint(args.model)
    table = _load_data(args)
    train = load_table(args.train_table) if args.train_table else None
    metrics = evaluate(table, model, train_table=train, ablation=args.ablation,
                       ablation_seeds=tuple(range(args.seeds)), max_epochs=args.max_epochs,
                       progress=lambda msg: print(msg, file=sys.stderr))
    argv = sys.argv[sys.argv.index("eval") + 1:] if "eval" in sys.argv else []
    command = "geocond eval " + " ".join(shlex.quote(a) for a in argv) if argv else ""
    title = args.title or f"GeoCond evaluation: {args.data.name} ({args.split})"
    paths = write_report(args.report, metrics, table, title, command=command)
    a = metrics["ause"]
    print(f"{metrics['n_pairs']} pairs: AUSE geocond {a['geocond']:.3f}, native {a['native']:.3f}, "
          f"orbit {a.get('orbit', float('nan')):.3f}; AUC@30 ff {metrics['auc']['ff']['30']:.1f} "
          f"ba {metrics['auc']['ba']['30']:.1f} gate {metrics['auc']['gate']['30']:.1f}; report {paths['report']}")
    return 0
