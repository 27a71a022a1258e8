#!/usr/bin/env bash
# The control-signal experiments of issues 7 and 15 (paper Sec. 4.5 and appendix) for the shipped indoor head,
# out of distribution on the outdoor family. Needs the tables of `make model` (build/tables/mix-80 and, for the
# silent head, build/tables/silent-indoor-24).
# Reports: reports/control_<name>/ (report.md, metrics.json, PNG). About 10 minutes on 2 cores.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
TABLE=${TABLE:-build/tables/mix-80}
MODEL=geocond_core/models/geocond_indoor.pt
geocond control calibration --model "$MODEL" --table "$TABLE" --ood-family outdoor --report reports/control_calibration
geocond control curation --model "$MODEL" --table "$TABLE" --ood-family outdoor --report reports/control_curation
geocond control posegraph --model "$MODEL" --table "$TABLE" --family outdoor --workers 2 --report reports/control_posegraph
geocond control posegraph --model "$MODEL" --table "$TABLE" --family outdoor --workers 2 --backbone classical-silent \
    --report reports/control_posegraph_silent
# the same with the silent backbone's own head, calibrated on its table (`make model` step 4)
geocond control posegraph --model geocond_core/models/geocond_silent.pt --table build/tables/silent-indoor-24 \
    --family outdoor --workers 2 --backbone classical-silent --report reports/control_posegraph_silent_head \
    --title "Pose-graph fusion of independent two-view edges (outdoor), classical-silent, silent head (geocond_silent)"
# the pipeline the nodes run: overlapping 5-frame tuples (stride 2), classical-silent and classical (no table needed)
geocond control posegraph-streams --model "$MODEL" --streams 6 --frames 11 --workers 2 \
    --report reports/control_posegraph_streams
# the silent backbone with its own head (geocond_silent.pt, `make model` step 4)
geocond control posegraph-streams --backbone classical-silent --model geocond_core/models/geocond_silent.pt \
    --streams 6 --frames 11 --workers 2 --report reports/control_posegraph_streams_silent_head \
    --title "Pose graph over overlapping-tuple streams, silent head (geocond_silent)"
geocond control capture --model "$MODEL" --table "$TABLE" --family outdoor --workers 2 --report reports/control_capture
geocond control streaming --model "$MODEL" --table "$TABLE" --family outdoor --workers 2 --report reports/control_streaming
