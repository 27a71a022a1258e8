#!/usr/bin/env python
"""NEES / coverage of the covariances the predictor publishes, on a bag with ground truth (issue 18).

    python scripts/covariance_bag.py bags/demo/demo.mcap --model geocond_core/models/geocond_general.pt

Runs the predictor's computation over the bag (geocond_ros.offline.evaluate_bag: the same
messages, through CDR): with the covariance model beside the checkpoint, or ``--covariance`` ("covariance
model": bundle adjustment's variances, the file's ``ba_source``, for refined edges when it has BA scales,
else the learned one), with its learned part alone ("learned only", when it has BA scales) and with the u-derived
fallback, and prints, for the trusted edges (KEEP / REFINE), the rotation and
translation-direction NEES median and 95 % coverage of the recommended pose (refined when refined)
as JSON (``n`` per block: the direction block leaves out pairs whose ground-truth centres coincide). The
covariance is read back from the messages.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def bag_consistency(run) -> dict:
    from geocond_core.evaluation.covariance_consistency import consistency_from_nees, covariance_nees
    from geocond_core.geometry import relative_pose
    from geocond_core.control.decisions import KEEP, REFINE

    e = run.edges
    m = (e["decision"] == KEEP) | (e["decision"] == REFINE)
    known = np.array([int(a) in run.gt and int(b) in run.gt for a, b in e["frame_ids"]])
    m &= known
    T_rec = np.where(e["refined"][:, None, None], e["T_refined"], e["T_ff"])[m]
    T_gt = np.stack([relative_pose(run.gt[int(a)], run.gt[int(b)]) for a, b in e["frame_ids"][m]])
    return consistency_from_nees(covariance_nees(T_rec, T_gt, e["covariance"][m]))


def main(argv=None) -> int:
    from geocond_core.learn.head import load_checkpoint
    from geocond_ros.edges import resolve_covariance_model
    from geocond_ros.offline import evaluate_bag

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("bag", type=Path)
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--covariance", type=Path, default=None, help="covariance model (default: <model>.cov.json)")
    ap.add_argument("--refinement", default="gated", choices=["off", "gated", "always"])
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = ap.parse_args(argv)
    from dataclasses import replace

    head = load_checkpoint(args.model)
    model = resolve_covariance_model(args.model, str(args.covariance or ""), head.model_id)
    if model is None:
        raise SystemExit(f"no covariance model beside {args.model}")
    settings = [("covariance model", model)]
    if model.ba_scales is not None:
        settings.append(("learned only", replace(model, ba_scales=None)))
    settings.append(("u-derived fallback", None))
    res = {}
    for name, cov in settings:
        run = evaluate_bag(args.bag, head, refinement=args.refinement, covariance_model=cov)
        c = bag_consistency(run)
        res[name] = {"n": c["n"], **{b: {k: c[b][k] for k in ("n", "nees_median", "coverage95")}
                                     for b in ("rotation", "direction")}}
        print(name, json.dumps(res[name]), file=sys.stderr, flush=True)
    text = json.dumps({"bag": str(args.bag), "model": str(args.model), "refinement": args.refinement, **res}, indent=2)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
