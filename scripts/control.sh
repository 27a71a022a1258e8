#!/usr/bin/env bash
# The control-signal experiments of issue 7 (paper Sec. 4.5 and appendix) for the shipped indoor head,
# out of distribution on the outdoor family. Needs the table of `make model` (build/tables/mix-80).
# Reports: reports/control_<name>/ (report.md, metrics.json, PNG). About 10 minutes on 2 cores.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
TABLE=${TABLE:-build/tables/mix-80}
MODEL=geocond_core/models/geocond_indoor.pt
geocond control calibration --model "$MODEL" --table "$TABLE" --ood-family outdoor --report reports/control_calibration
geocond control curation --model "$MODEL" --table "$TABLE" --ood-family outdoor --report reports/control_curation
geocond control posegraph --model "$MODEL" --table "$TABLE" --family outdoor --workers 2 --report reports/control_posegraph
geocond control capture --model "$MODEL" --table "$TABLE" --family outdoor --workers 2 --report reports/control_capture
geocond control streaming --model "$MODEL" --table "$TABLE" --family outdoor --workers 2 --report reports/control_streaming
