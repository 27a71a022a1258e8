#!/usr/bin/env bash
# Rebuild the real-photo development set and its evaluation reports (`make real REAL=/path`).
#   REAL: a local copy of the Strecha et al. (CVPR 2008) benchmark in the layout of
#         openMVG/SfM_quality_evaluation (one folder per scene with images/ and gt_dense_cameras/),
#         e.g. a clone's Benchmarking_Camera_Calibration_2008 folder, or shared/real/strecha.
#   1. geocond import strecha: scene folders under build/real/strecha/<scene> (photos downscaled to
#      320 px on the long side, K rescaled: the classical backbone's working size, the size of the
#      rendered training frames; benchmarks/bench_real_resolution.py times one tuple per size),
#   2. two tables, splits disjoint by place (castle-P19 + castle-P30 = castle: train;
#      fountain-P11: val; Herz-Jesus-P8 + Herz-Jesus-P25 and entry-P10: test):
#        build/tables/real-tuples5: 5-frame tuples, 4 windows of consecutive views + 12 random
#          subsets across each scene (wide baselines, low overlap, large rotations),
#        build/tables/real-pairs2: 2-frame pairs, 8 neighbouring + 32 random pairs per scene,
#   3. the shipped heads on every split of both tables (train, val, test, and all six scenes, none
#      of which the shipped heads saw): reports/real_<table>_<head>_<split>/.
# Nothing of the photos is written into the repository (build/ is ignored).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
: "${REAL:?set REAL=/path/to/strecha (a folder of benchmark scenes)}"
OUT=build/real/strecha
MAXSIZE=${MAXSIZE:-320}
WORKERS=${WORKERS:-2}
BOOT=${BOOT:-1000}
MODELS=geocond_core/models

geocond import strecha "$REAL" "$OUT" --max-size "$MAXSIZE" --overwrite

SPLITS=(--from "train=$OUT/castle-P19" --from "train=$OUT/castle-P30" --from "val=$OUT/fountain-P11"
        --from "test=$OUT/Herz-Jesus-P8" --from "test=$OUT/Herz-Jesus-P25" --from "test=$OUT/entry-P10")
geocond dataset build "${SPLITS[@]}" --tuple-size 5 --tuples-per-scene 4 --wide-tuples 12 --seed 0 \
    --workers "$WORKERS" --out build/tables/real-tuples5
geocond dataset build "${SPLITS[@]}" --tuple-size 2 --tuples-per-scene 8 --wide-tuples 32 --seed 0 \
    --workers "$WORKERS" --out build/tables/real-pairs2

if [[ "${EVAL:-1}" != 0 ]]; then
  for table in tuples5 pairs2; do
    for head in indoor general; do
      for split in train val test all; do
        geocond eval "build/tables/real-$table" --model "$MODELS/geocond_$head.pt" --split "$split" \
            --boot "$BOOT" --report "reports/real_${table}_${head}_${split}" \
            --title "Shipped $head head on real photos (Strecha), $table, $split split"
      done
    done
  done
fi

# 4. A head trained on real AND rendered scenes (issue 14, item 4): the real train scenes (castle, tuples and
#    pairs) + the rendered table cov-16 (16 scenes per family, seed 1; its scene seeds differ from mix-80's,
#    so none of the rendered scenes of the mix-80 reports is in it), early stopping and teacher choice on the
#    val scenes (fountain-P11 + cov-16 val). Candidates compared on the val scenes only (VAL=1 prints them):
#    all features (chosen: lowest mean AUSE over fountain-P11 tuples and pairs), no native_conf, no
#    covisibility. geocond_real.pt is the shipped default head (see README, real photos); its edge
#    covariance model geocond_real.cov.json is fitted on cov-16 beside it.
if [[ "${REALHEAD:-1}" != 0 ]]; then
  geocond dataset build --family indoor --family object --family outdoor --scenes 16 --permutations 2 \
      --seed 1 --workers "$WORKERS" --out build/tables/cov-16
  MIX=(build/tables/real-tuples5 build/tables/real-pairs2 build/tables/cov-16)
  if [[ "${TRAIN:-1}" != 0 ]]; then
    geocond train "${MIX[@]}" --teacher auto --seed 0 --quiet --out "$MODELS/geocond_real.pt"
    geocond covariance fit build/tables/cov-16 --model "$MODELS/geocond_real.pt"
  fi
  if [[ "${VAL:-0}" != 0 ]]; then
    mkdir -p build/real-heads
    geocond train "${MIX[@]}" --teacher gt --seed 0 --quiet --drop-feature native_conf --out build/real-heads/mix-nonative.pt
    geocond train "${MIX[@]}" --teacher auto --seed 0 --quiet --drop-feature covisibility --out build/real-heads/mix-nocovis.pt
    geocond train build/tables/real-tuples5 build/tables/real-pairs2 --teacher auto --seed 0 --quiet \
        --drop-feature native_conf --out build/real-heads/real-nonative.pt
    python - "$MODELS"/geocond_{indoor,general,real}.pt build/real-heads/{mix-nonative,mix-nocovis,real-nonative}.pt <<'PY'
import sys

from geocond_core.learn.head import load_checkpoint
from geocond_core.metrics import ause
from geocond_core.pairtable import load_table

tabs = {n: load_table(f"build/tables/{n}").split("val") for n in ("real-tuples5", "real-pairs2", "cov-16")}
print("validation AUSE | " + " | ".join(tabs))
for path in sys.argv[1:]:
    m = load_checkpoint(path)
    print(path, *(f"{ause(t['err_ff'], m.predict(t['phi'], t['psi']).uncertainty):.4f}" for t in tabs.values()), sep=" | ")
print("native", *(f"{ause(t['err_ff'], t['native']):.4f}" for t in tabs.values()), sep=" | ")
PY
  fi
  if [[ "${EVAL:-1}" != 0 ]]; then
    for table in tuples5 pairs2; do
      for split in val test; do
        geocond eval "build/tables/real-$table" --model "$MODELS/geocond_real.pt" --split "$split" --boot "$BOOT" \
            --report "reports/real_${table}_real_${split}" \
            --title "Real+rendered head (geocond_real) on real photos (Strecha), $table, $split split"
      done
    done
    # rendered side by side: the cov-16 test scenes (none trained on by any of the three heads)
    for head in real general indoor; do
      geocond eval build/tables/cov-16 --model "$MODELS/geocond_$head.pt" --split test --boot "$BOOT" \
          --report "reports/real_rendered_cov16_${head}_test" \
          --title "geocond_$head on the rendered cov-16 test scenes (3 families)"
    done
  fi
fi

# One summary table of every report above (reports/real_summary.md): GeoCond's AUSE against the best
# single-pass baseline of the backbone (native confidence, its lost-frame flag, parallax, inlier ratio).
python - <<'PY'
import json
from pathlib import Path

import numpy as np

from geocond_core.pairtable import load_table

SINGLE = ("native", "backbone_flag", "parallax", "inlier")
lines = ["# Shipped heads on real photos (Strecha et al. 2008, six scenes, four places)", "",
         "Heads: indoor, general (rendered mix-80 only), real (geocond_real.pt: real castle train scenes + rendered "
         "cov-16, val and test splits only, it was trained on the train split).", "",
         "Generated by `scripts/make_real.sh` (`make real REAL=...`) from the reports `reports/real_*`. AUSE: lower is "
         "better, 95% scene-bootstrap interval in brackets (none for a single scene). Best single-pass: the lowest "
         "AUSE of " + ", ".join(SINGLE) + " (the backbone's own signals and the simplest geometric cues; the "
         "orbit teacher costs K + 1 = 7 passes). Target of issue 14: ratio <= 0.8 on the test scenes.", "",
         "| table | head | split | pairs | GT rot > 30 deg | median err | GeoCond AUSE | best single-pass | ratio | orbit K=6 | AUC@30 ff / ba / gate |",
         "|---|---|---|---|---|---|---|---|---|---|---|"]
for table in ("tuples5", "pairs2"):
    tab_dir = Path(f"build/tables/real-{table}")
    if not (tab_dir / "meta.json").is_file():
        continue
    t = load_table(tab_dir)
    for head in ("indoor", "general", "real"):
        for split in ("train", "val", "test", "all"):
            p = Path(f"reports/real_{table}_{head}_{split}/metrics.json")
            if not p.is_file():
                continue
            m = json.loads(p.read_text())
            s = t if split == "all" else t.split(split)
            w = np.clip(s["psi_gt"][:, 3], -1, 1) if "psi_gt" in s.columns else None
            rot = f"{100 * np.mean(np.degrees(2 * np.arccos(np.abs(w))) > 30):.0f} %" if w is not None else "-"
            a, iv = m["ause"], m.get("intervals", {}).get("ause", {})

            def fmt(k):
                ci = iv.get(k)
                c = f" [{ci[0]:.3f}, {ci[1]:.3f}]" if ci and None not in ci else ""
                return f"{a[k]:.3f}{c}"

            best = min((k for k in SINGLE if k in a), key=lambda k: a[k])
            auc = m["auc"]
            lines.append(f"| {table} | {head} | {split} | {m['n_pairs']} ({m['n_scenes']} scenes) | {rot} | "
                         f"{m['median_err_ff']:.2f} | {fmt('geocond')} | {best} {fmt(best)} | "
                         f"{a['geocond'] / a[best]:.2f} | {fmt('orbit') if 'orbit' in a else '-'} | "
                         f"{auc['ff']['30']:.1f} / {auc['ba']['30']:.1f} / {auc['gate']['30']:.1f} |")
Path("reports/real_summary.md").write_text("\n".join(lines) + "\n")
print("\n".join(lines))
PY
