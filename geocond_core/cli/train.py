"""``geocond train TABLE [TABLE ...] --teacher T [--residual] --seed K --out MODEL``: fit a GeoCond head.

Several tables are concatenated (:func:`geocond_core.learn.train.concat_tables`), each row keeping its
scene's split, e.g. real-photo tables and a rendered one; ``--drop-feature`` removes inputs.

``--teacher auto`` trains one head per teacher and keeps the one with the lowest validation AUSE
(:func:`geocond_core.learn.train.select_teacher`); the checkpoint records every teacher's score.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from geocond_core.learn.config import FEATURE_NAMES, PSI_NAMES, TEACHERS, TrainConfig


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train a GeoCond head on a pair table",
                       description="Train the GeoCond head (paper losses, early stopping on the val split), "
                                   "Platt-calibrate P(e > tau) and choose the gate threshold (best AUC@30) on the "
                                   "val split, and write one checkpoint file.")
    p.add_argument("table", type=Path, nargs="+",
                   help="pair table folder(s) (from `geocond dataset build`); several are concatenated, every "
                        "scene keeping its split (a scene in two tables must have the same split in both)")
    p.add_argument("--teacher", choices=TEACHERS + ("auto",), default="orbit",
                   help="uncertainty target: orbit variance, GT pose error, GT failure labels, or cycle residual; "
                        "auto: train each and keep the lowest validation AUSE")
    p.add_argument("--residual", action="store_true", help="also train the SE(3) residual branch (lambda_r = 2)")
    p.add_argument("--seed", type=int, default=0, help="seed of the initialisation and the batches")
    p.add_argument("--out", type=Path, required=True, help="checkpoint file to write (.pt)")
    p.add_argument("--family", action="append", help="train on these families only (repeatable)")
    p.add_argument("--max-epochs", type=int, default=TrainConfig.max_epochs,
                   help="epochs at most (early stopping on the val split ends sooner)")
    p.add_argument("--tau", type=float, default=30.0, help="failure threshold of the calibration, degrees")
    p.add_argument("--drop-feature", action="append", default=[], choices=FEATURE_NAMES + PSI_NAMES,
                   metavar="NAME", help="remove this input feature (repeatable; its standardised value is always 0), "
                                        f"one of {', '.join(FEATURE_NAMES + PSI_NAMES)}")
    p.add_argument("--quiet", action="store_true", help="no progress bar (there is none without a terminal either)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from geocond_core.evaluation.evaluate import best_gate_threshold
    from geocond_core.learn.calibration import PlattScaler
    from geocond_core.learn.head import save_checkpoint
    from geocond_core.learn.train import concat_tables, select_teacher, train_head
    from geocond_core.metrics import ause
    from geocond_core.pairtable import load_table

    auto = args.teacher == "auto"
    cfg = TrainConfig(teacher="orbit" if auto else args.teacher, residual=args.residual, seed=args.seed,
                      max_epochs=args.max_epochs, tau_deg=args.tau,
                      drop_features=tuple(getattr(args, "drop_feature", None) or ()))  # (checked before any table)
    paths = args.table if isinstance(args.table, list) else [args.table]
    tables = [load_table(p) for p in paths]
    table = tables[0] if len(tables) == 1 else concat_tables(tables)
    if args.family:
        table = table.select(np.isin(table["family"], args.family))
        table = type(table)(table.columns, dict(table.meta, families=sorted(args.family)))
    bars: dict[str, object] = {}

    def progress(teacher: str, epoch: int, rec: dict) -> None:
        if args.quiet:
            return
        if teacher not in bars:
            from tqdm import tqdm

            for other in bars.values():
                other.close()
            bars[teacher] = tqdm(total=cfg.max_epochs, desc=f"train ({teacher})", unit="epoch", file=sys.stderr,
                                 disable=None)  # None: silent without a terminal
        bars[teacher].update(1)
        bars[teacher].set_postfix(val_loss=f"{rec['val_L']:.4f}")

    if auto:
        result, selection = select_teacher(table, cfg, progress=progress)
    else:
        result, selection = train_head(table, cfg, progress=lambda e, r: progress(cfg.teacher, e, r)), None
    for bar in bars.values():
        bar.close()
    model = result.model
    if selection is not None:
        print("teacher selection, validation AUSE: " + ", ".join(f"{t} {a:.4f}" for t, a in selection.items())
              + f" -> {model.teacher}")
    val = table.split("val")
    out_val = model.predict(val["phi"], val["psi"])
    u_val = out_val.uncertainty
    fail = (val["err_ff"] > args.tau).astype(int)
    if 0 < fail.sum() < len(fail):
        scaler = PlattScaler().fit(u_val, fail)
        model.calibration = {"a": float(scaler.a), "b": float(scaler.b), "tau_deg": float(args.tau),
                             "split": "val", "n": int(len(fail))}
    else:
        print(f"warning: val split has {'no' if fail.sum() == 0 else 'only'} failures > {args.tau} deg; "
              "checkpoint left uncalibrated", file=sys.stderr)
    model.gate_threshold = best_gate_threshold(val["err_ff"], val["err_ba"], out_val.gate)
    model.metrics = dict(model.metrics, val_ause=float(ause(val["err_ff"], u_val)),
                         val_ause_native=float(ause(val["err_ff"], val["native"])),
                         **({"teacher_selection": selection} if selection is not None else {}))
    save_checkpoint(model, args.out)
    print(f"wrote {args.out}: {model.model_id}, best epoch {result.best_epoch}, "
          f"val AUSE {model.metrics['val_ause']:.3f} (native {model.metrics['val_ause_native']:.3f}), "
          f"gate threshold {model.gate_threshold:g} (best validation AUC@30)")
    return 0
