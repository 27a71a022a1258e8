#!/usr/bin/env bash
# Set up GeoCond-ROS on a fresh Debian 12 machine with Python 3.11, cmake and g++:
#   1. the project venv (.venv) with every dependency pinned in requirements.lock,
#   2. geocond_core / geocond_ros installed editable (console scripts `geocond`, nodes),
#   3. msg_defs built with plain cmake into the venv prefix (no colcon),
#   4. the environment check (pins of the ROS 2 Jazzy wheels and friends).
# Idempotent: each step runs only when its inputs changed (content hashes in .venv/.stamp-*).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${GEOCOND_VENV:-$ROOT/.venv}"
PYTHON="${PYTHON:-python3.11}"
JOBS="${JOBS:-2}"
cd "$ROOT"

say() { printf '[setup] %s\n' "$*"; }
die() { printf '[setup] ERROR: %s\n' "$*" >&2; exit 1; }
hash_of() { cat "$@" | sha256sum | cut -c1-16; }
stamp_ok() { [ -f "$VENV/.stamp-$1" ] && [ "$(cat "$VENV/.stamp-$1")" = "$2" ]; }

command -v "$PYTHON" >/dev/null || PYTHON=python3
"$PYTHON" -c 'import sys; assert sys.version_info[:2] == (3, 11)' 2>/dev/null \
  || die "Python 3.11 is required (the ROS 2 Jazzy wheels and torch 2.13.0+cpu are cp311); found $("$PYTHON" --version 2>&1)"
command -v cmake >/dev/null || die "cmake is missing (Debian: apt-get install -y cmake)"
command -v g++ >/dev/null || die "g++ is missing (Debian: apt-get install -y g++)"

# 1. venv + pinned dependencies --------------------------------------------------------------
[ -x "$VENV/bin/python" ] || { say "creating venv $VENV"; "$PYTHON" -m venv "$VENV"; }
PY="$VENV/bin/python"
H_REQ=$(hash_of requirements.lock)
if ! stamp_ok requirements "$H_REQ"; then
  say "installing pinned dependencies (requirements.lock)"
  FIND_LINKS=()
  # The CPU build of torch lies on disk; PyPI only serves CUDA builds of it.
  [ -d /opt/wheels ] && FIND_LINKS=(--find-links /opt/wheels)
  "$PY" -m pip install --disable-pip-version-check -q "${FIND_LINKS[@]}" -r requirements.lock
  echo "$H_REQ" > "$VENV/.stamp-requirements"
  rm -f "$VENV/.stamp-package"
fi

# 2. the project itself (editable) -----------------------------------------------------------
H_PKG=$(hash_of setup.py package.xml)
if ! stamp_ok package "$H_PKG"; then
  say "installing geocond (editable)"
  "$PY" -m pip install --disable-pip-version-check -q --no-deps --no-build-isolation -e .
  echo "$H_PKG" > "$VENV/.stamp-package"
fi

# 3. msg_defs with plain cmake into the venv prefix -------------------------------------------
H_MSG=$(hash_of msg_defs/package.xml msg_defs/CMakeLists.txt msg_defs/msg/*.msg msg_defs/srv/*.srv)
if ! stamp_ok msg_defs "$H_MSG" || ! "$PY" -c 'import msg_defs.msg, msg_defs.srv' 2>/dev/null; then
  say "building msg_defs"
  BUILD="$VENV/.ros_build/msg_defs"
  rm -rf "$BUILD"
  T0=$(date +%s)
  AMENT_PREFIX_PATH="$VENV" cmake -S msg_defs -B "$BUILD" -Wno-dev \
      -DCMAKE_PREFIX_PATH="$VENV" -DCMAKE_INSTALL_PREFIX="$VENV" \
      -DPython3_EXECUTABLE="$PY" -DBUILD_TESTING=OFF -DCMAKE_BUILD_TYPE=Release > "$VENV/.msg_defs-build.log" 2>&1 \
      || { tail -40 "$VENV/.msg_defs-build.log"; die "msg_defs: cmake configure failed (log: $VENV/.msg_defs-build.log)"; }
  AMENT_PREFIX_PATH="$VENV" cmake --build "$BUILD" -j"$JOBS" >> "$VENV/.msg_defs-build.log" 2>&1 \
      || { tail -40 "$VENV/.msg_defs-build.log"; die "msg_defs: build failed (log: $VENV/.msg_defs-build.log)"; }
  cmake --install "$BUILD" >> "$VENV/.msg_defs-build.log" 2>&1 || die "msg_defs: install failed"
  echo "$H_MSG" > "$VENV/.stamp-msg_defs"
  say "msg_defs built and installed in $(( $(date +%s) - T0 )) s"
fi

# 4. environment check -------------------------------------------------------------------------
# shellcheck disable=SC1091
. "$ROOT/scripts/env.sh"
GEOCOND_SKIP_ENV_CHECK=1 python -c "import sys; from geocond_ros.envcheck import main; sys.exit(main())"

# 5. the compiled features kernel (numba; cached in geocond_core/learn/__pycache__) -------------
# compiled here once (about 20 s on first use) so that no node or test compiles it on its first batch;
# a no-op (0.4 s) while the cache is current
python -c "from geocond_core.learn.features import warm_up; warm_up()" \
  || die "the features kernel failed to compile (numba); see the error above"
