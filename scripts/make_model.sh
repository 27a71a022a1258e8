#!/usr/bin/env bash
# Reproduce the shipped GeoCond checkpoints and their evaluation reports (`make model`).
#   1. one scene-disjoint table over the three rendered families (build/tables/mix, resumable),
#   2. geocond_indoor.pt: trained on the indoor family only, its teacher chosen on the indoor
#      validation scenes (`--teacher auto`: one head per teacher, lowest validation AUSE kept),
#      evaluated on held-out indoor scenes and zero-shot on object and outdoor,
#   3. geocond_general.pt: the same on the train / validation splits of all three families,
#   4. the silent backbone (classical-silent): the outdoor scenes through it, and geocond_silent.pt trained
#      on its indoor scenes (one head per backbone).
# Reports go to reports/<name>/ (report.md, metrics.json, PNG plots).
# TRAIN=0 skips step 2-3's training and re-evaluates the shipped checkpoints (e.g. after a change
# of the evaluator); the table is still built, or reused when it exists.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
SCENES=${SCENES:-80}
TABLE=build/tables/mix-$SCENES
MODELS=geocond_core/models
mkdir -p "$MODELS" reports

geocond dataset build --family indoor --family object --family outdoor --scenes "$SCENES" \
    --seed 0 --workers 2 --out "$TABLE"

if [[ "${TRAIN:-1}" != 0 ]]; then
  geocond train "$TABLE" --family indoor --teacher auto --seed 0 --out "$MODELS/geocond_indoor.pt"
  geocond train "$TABLE" --teacher auto --seed 0 --out "$MODELS/geocond_general.pt"
fi

# the indoor validation scenes: where the gate threshold is chosen (its operating-point table)
geocond eval "$TABLE" --model "$MODELS/geocond_indoor.pt" --split val --family indoor \
    --report reports/indoor_validation --title "Indoor head, indoor validation scenes (model selection)"
# learned baselines and ablation heads are trained on the indoor train/val scenes, like the head
geocond eval "$TABLE" --model "$MODELS/geocond_indoor.pt" --split test --family indoor \
    --train-table "$TABLE" --train-family indoor --ablation --learning-curve 14,28,56 \
    --report reports/indoor_in_domain --title "Indoor head, held-out indoor scenes"
for fam in object outdoor; do
  geocond eval "$TABLE" --model "$MODELS/geocond_indoor.pt" --split all --family "$fam" \
      --train-table "$TABLE" --train-family indoor --ablation --learning-curve 14,28,56 \
      --report "reports/indoor_zero_shot_$fam" --title "Indoor head, zero-shot on $fam"
done
for fam in indoor object outdoor; do
  geocond eval "$TABLE" --model "$MODELS/geocond_general.pt" --split test --family "$fam" \
      --report "reports/general_$fam" --title "General head, held-out $fam scenes"
done
# the silent backbone (issue 15): the same first outdoor scenes through classical-silent (never flags
# a frame lost), the indoor head zero-shot on them
SILENT_SCENES=${SILENT_SCENES:-12}
SILENT=build/tables/silent-outdoor-$SILENT_SCENES
python scripts/build_backbone_table.py --backbone classical-silent --family outdoor --scenes "$SILENT_SCENES" \
    --workers 2 --out "$SILENT"
geocond eval "$SILENT" --model "$MODELS/geocond_indoor.pt" --split all --family outdoor \
    --report reports/silent_zero_shot_outdoor \
    --title "Indoor head, zero-shot on outdoor, classical-silent backbone ($SILENT_SCENES scenes)"
# the head of the silent backbone (issue 15): trained on the first indoor scenes of the same plan through
# classical-silent (one head per backbone: `geocond train` refuses mixed backbones), teacher chosen on
# their val split; reported on train / val / test and zero-shot on the outdoor silent table above
SILENT_TRAIN_SCENES=${SILENT_TRAIN_SCENES:-24}
SILENT_TRAIN=build/tables/silent-indoor-$SILENT_TRAIN_SCENES
python scripts/build_backbone_table.py --backbone classical-silent --family indoor --scenes "$SILENT_TRAIN_SCENES" \
    --workers 2 --out "$SILENT_TRAIN"
if [[ "${TRAIN:-1}" != 0 ]]; then
  geocond train "$SILENT_TRAIN" --teacher auto --seed 0 --out "$MODELS/geocond_silent.pt"
fi
for s in train val test; do
  name=$s; [ $s = val ] && name=validation
  geocond eval "$SILENT_TRAIN" --model "$MODELS/geocond_silent.pt" --split $s --boot 1000 --quiet \
      --report "reports/silent_indoor_$name" \
      --title "Silent head (geocond_silent), classical-silent indoor scenes, $s split"
done
geocond eval "$SILENT" --model "$MODELS/geocond_silent.pt" --split all --family outdoor --boot 1000 --quiet \
    --report reports/silent_head_zero_shot_outdoor \
    --title "Silent head (geocond_silent), zero-shot on outdoor, classical-silent backbone ($SILENT_SCENES scenes)"
