#!/usr/bin/env bash
# Re-resolve requirements.in in a scratch venv and write requirements.lock (all pins).
# The ROS wheels install metadata-only dists (rclpy, std_msgs, ... without the ros- prefix) that
# are not on PyPI; they are dropped from the lock, their ros-* parents pin them.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT
python3.11 -m venv "$TMP/venv"
"$TMP/venv/bin/pip" install -q --find-links /opt/wheels -r "$ROOT/requirements.in"
{
  echo "# Full pin set of the GeoCond-ROS venv (Debian 12, CPython 3.11, x86_64). Installed by scripts/setup.sh."
  echo "# Top-level choices live in requirements.in; regenerate with: make lock"
  echo "# torch is the CPU build that lies on disk (/opt/wheels); never let a resolver pull a CUDA build."
  "$TMP/venv/bin/pip" freeze --all | grep -vE '^(pip|wheel)==' \
    | grep -vE '^(action_msgs|ament_cmake_test|builtin_interfaces|diagnostic_msgs|geometry_msgs|lifecycle_msgs|rcl_interfaces|rclpy|rcutils|rmw_dds_common|rosgraph_msgs|rosidl_[a-z_]+|sensor_msgs|service_msgs|std_msgs|type_description_interfaces|unique_identifier_msgs|visualization_msgs)=='
} > "$ROOT/requirements.lock"
echo "wrote $ROOT/requirements.lock ($(grep -vc '^#' "$ROOT/requirements.lock") pins)"
