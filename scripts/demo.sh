#!/usr/bin/env bash
# The main job (`make demo`): the bundled bag through the live node graph, then the reliability table.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
exec geocond demo "$@"
