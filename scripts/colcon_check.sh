#!/usr/bin/env bash
# Build gpv_pose with colcon in a throwaway workspace and start the node from the install space.
#
#   bash scripts/colcon_check.sh [VENV]        (VENV defaults to .venv, made by `make setup`)
#
# What it does:
#   1. installs the colcon wheels from PyPI into VENV if any is missing (colcon builds with the
#      interpreter it runs under, so colcon must live in the venv that has torch and rclpy:
#      that interpreter becomes the shebang of install/gpv_pose/lib/gpv_pose/gpv_pose_node);
#   2. copies the repository's files (tracked + untracked-not-ignored, as in the work tree) to
#      TMP/ws/src/gpv_pose -- a copy, so nothing colcon or setuptools writes lands in the repo
#      and edits made meanwhile do not leak into the build -- and runs
#      `colcon build --packages-select gpv_pose` there (COLCON_HOME in TMP: no user defaults);
#   3. checks the install space holds the node script, the model, the C source, package.xml,
#      the launch file and the two config files;
#   4. sources install/setup.sh and starts install/gpv_pose/lib/gpv_pose/gpv_pose_node (with
#      the installed params file and Fast DDS profile, a private ROS_DOMAIN_ID, localhost
#      discovery), waits for its "ready:" log line, checks from the process's own import log
#      (PYTHONVERBOSE) that the gpv_pose modules came from the install space, then stops it
#      with SIGINT and checks it exited 0 without a traceback.
# One line per check, then "colcon-check: N passed, M failed"; exit 1 on any failure.
# Environment: ROS_DOMAIN_ID (default random 1..101), GPV_COLCON_READY_TIMEOUT_S (default 120),
# GPV_COLCON_KEEP=1 keeps the temp dir (its path is printed).
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV_ARG="${1:-.venv}"
case "$VENV_ARG" in /*) VENV="$VENV_ARG" ;; *) VENV="$REPO/$VENV_ARG" ;; esac
PY="$VENV/bin/python"
READY_TIMEOUT_S="${GPV_COLCON_READY_TIMEOUT_S:-120}"
WHEELS=(colcon-core colcon-ros colcon-package-selection colcon-python-setup-py
        colcon-library-path colcon-output ros-jazzy-ament-package)

PASSED=0
FAILED=0
FAILURES=()
T0=$SECONDS
pass() { PASSED=$((PASSED + 1)); echo "PASS: $*"; }
fail() { FAILED=$((FAILED + 1)); FAILURES+=("$*"); echo "FAIL: $*"; }
# Print the summary line and exit (non-zero if anything failed).
finish() {
  echo "total time: $((SECONDS - T0)) s"
  echo "colcon-check: $PASSED passed, $FAILED failed"
  if [ "$FAILED" -ne 0 ]; then
    echo "colcon check FAILED ($FAILED):" >&2
    printf '  %s\n' "${FAILURES[@]}" >&2
    exit 1
  fi
  exit 0
}
# A failure the later checks cannot go on from: print it, the log tail, the summary, exit.
fatal() {
  fail "$1"
  if [ -n "${2:-}" ] && [ -f "$2" ]; then
    echo "---- last lines of $2 ----"
    # the node log also holds PYTHONVERBOSE's import trace: leave those lines out
    grep -v -E "^(#|import |Processing |Adding directory)" "$2" | tail -n 40 || true
    echo "----"
  fi
  finish
}

TMP=""
NODE_PID=""
cleanup() {
  if [ -n "$NODE_PID" ] && kill -0 "$NODE_PID" 2>/dev/null; then
    # a node left running by a failed check: SIGINT (lets Fast DDS free its shared memory),
    # SIGKILL after 5 s
    kill -INT "$NODE_PID" 2>/dev/null || true
    for _ in 1 2 3 4 5 6 7 8 9 10; do kill -0 "$NODE_PID" 2>/dev/null || break; sleep 0.5; done
    kill -KILL "$NODE_PID" 2>/dev/null || true
    wait "$NODE_PID" 2>/dev/null || true
  fi
  if [ -n "$TMP" ] && [ -d "$TMP" ]; then
    if [ "${GPV_COLCON_KEEP:-0}" = 1 ]; then echo "kept $TMP"; else rm -rf "$TMP"; fi
  fi
}
trap cleanup EXIT

# ---- 1. the colcon wheels in the venv -------------------------------------------------------
[ -x "$PY" ] || fatal "no python at $PY: create the venv first (make setup)"
t=$SECONDS
have_wheels() {
  [ -x "$VENV/bin/colcon" ] && "$PY" - "${WHEELS[@]}" <<'EOF'
import importlib.metadata as md, sys
missing = []
for name in sys.argv[1:]:
    try:
        md.version(name)
    except md.PackageNotFoundError:
        missing.append(name)
sys.exit(1 if missing else 0)
EOF
}
if have_wheels 2>/dev/null; then
  pass "colcon wheels already in $VENV ($((SECONDS - t)) s)"
else
  PIP_LOG="$(mktemp)"
  if "$PY" -m pip install -q --disable-pip-version-check "${WHEELS[@]}" >"$PIP_LOG" 2>&1 \
      && have_wheels; then
    rm -f "$PIP_LOG"
    pass "colcon wheels installed into $VENV ($((SECONDS - t)) s)"
  else
    fatal "pip could not install the colcon wheels into $VENV" "$PIP_LOG"
  fi
fi

# ---- 2. workspace and build -----------------------------------------------------------------
TMP="$(mktemp -d "${TMPDIR:-/tmp}/gpv_pose_colcon.XXXXXX")"
WS="$TMP/ws"
SRC="$WS/src/gpv_pose"
mkdir -p "$SRC"
t=$SECONDS
# Files as they are in the work tree: tracked (skipping ones deleted there) + untracked that are
# not ignored (what CI's clone would have once committed). Nothing ignored: no .venv, no build/.
(
  cd "$REPO"
  git ls-files -z --cached --others --exclude-standard \
    | while IFS= read -r -d '' f; do
        if [ -e "$f" ] || [ -L "$f" ]; then printf '%s\0' "$f"; fi
      done \
    | tar --null -T - -cf -
) | tar -xf - -C "$SRC" || fatal "could not copy the repository into $SRC"
[ -f "$SRC/package.xml" ] || fatal "package.xml missing from the copied source"
pass "source copied to a temp workspace ($(du -sh "$SRC" | cut -f1), $((SECONDS - t)) s)"

t=$SECONDS
BUILD_LOG="$TMP/colcon_build.log"
if (cd "$WS" && COLCON_HOME="$TMP/colcon_home" \
      "$VENV/bin/colcon" build --packages-select gpv_pose >"$BUILD_LOG" 2>&1); then
  pass "colcon build --packages-select gpv_pose ($((SECONDS - t)) s)"
else
  fatal "colcon build --packages-select gpv_pose failed" "$BUILD_LOG"
fi
# colcon/setuptools stderr (e.g. "byte-compiling is disabled" under PYTHONDONTWRITEBYTECODE)
if grep -q -i -E "warning|deprecat" "$BUILD_LOG"; then
  echo "note: colcon build printed warnings:"
  grep -i -E "warning|deprecat" "$BUILD_LOG" | sort -u | sed 's/^/  /'
fi

# ---- 3. the install space -------------------------------------------------------------------
PREFIX="$WS/install/gpv_pose"
NODE="$PREFIX/lib/gpv_pose/gpv_pose_node"
SITE="$(cd "$PREFIX" && ls -d lib/python3*/site-packages 2>/dev/null | head -n 1 || true)"
[ -n "$SITE" ] || fatal "no lib/python3*/site-packages in $PREFIX"
SITE="$PREFIX/$SITE"
check_file() {  # PATH LABEL
  if [ -s "$1" ]; then pass "installed: $2"; else fail "missing from the install space: $2"; fi
}
if [ -x "$NODE" ]; then pass "installed: lib/gpv_pose/gpv_pose_node (executable)"
else fail "missing from the install space: lib/gpv_pose/gpv_pose_node (executable)"; fi
for MODEL in default fast; do  # the packaged models (gpv_pose_core.model.checkpoints)
  MODEL_REL="gpv_pose_core/model/weights/gpv_pose_$MODEL.safetensors"
  if [ -s "$SITE/$MODEL_REL" ] && cmp -s "$SITE/$MODEL_REL" "$SRC/$MODEL_REL"; then
    pass "installed: packaged model $MODEL ${SITE#"$PREFIX/"}/$MODEL_REL (same bytes as the source)"
  else
    fail "packaged model $MODEL missing or different: ${SITE#"$PREFIX/"}/$MODEL_REL"
  fi
done
check_file "$SITE/gpv_pose_core/model/ops/native/gcn3d_kernels.c" \
  "C source ${SITE#"$PREFIX/"}/gpv_pose_core/model/ops/native/gcn3d_kernels.c"
if ls "$SITE"/gpv_pose_core/model/ops/native/gcn3d_kernels_generic*.so >/dev/null 2>&1; then
  pass "installed: native kernels built at install ($(cd "$SITE/gpv_pose_core/model/ops/native" \
    && ls gcn3d_kernels_*.so | sed -E 's/gcn3d_kernels_([a-z0-9]+).*/\1/' | tr '\n' ' '))"
else
  fail "no native kernels built at install in ${SITE#"$PREFIX/"}/gpv_pose_core/model/ops/native"
fi
check_file "$PREFIX/share/gpv_pose/package.xml" "share/gpv_pose/package.xml"
check_file "$PREFIX/share/gpv_pose/launch/gpv_pose.launch.py" "share/gpv_pose/launch/gpv_pose.launch.py"
check_file "$PREFIX/share/gpv_pose/config/gpv_pose.yaml" "share/gpv_pose/config/gpv_pose.yaml"
check_file "$PREFIX/share/gpv_pose/config/fastdds_large_data.xml" \
  "share/gpv_pose/config/fastdds_large_data.xml"
if [ -e "$PREFIX/share/ament_index/resource_index/packages/gpv_pose" ]; then
  pass "installed: ament index marker share/ament_index/resource_index/packages/gpv_pose"
else
  fail "missing from the install space: share/ament_index/resource_index/packages/gpv_pose"
fi
[ -x "$NODE" ] || fatal "cannot start the node: $NODE is missing"
SHEBANG="$(head -n 1 "$NODE")"
if [ "$(readlink -f "${SHEBANG#\#!}")" = "$(readlink -f "$PY")" ]; then
  pass "node script runs under the venv's python (${SHEBANG#\#!})"
else
  fail "node script's interpreter is ${SHEBANG#\#!}, not $PY"
fi
echo "note: launch/gpv_pose.launch.py is not run here: launch_ros (and the ros2 CLI) has no" \
  "PyPI wheel; it is only checked to be installed"

# ---- 4. start the node from the install space -----------------------------------------------
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$((RANDOM % 101 + 1))}"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export FASTRTPS_DEFAULT_PROFILES_FILE="$PREFIX/share/gpv_pose/config/fastdds_large_data.xml"
export ROS_LOG_DIR="$TMP/ros_log"
# The install space's environment: install/setup.sh (colcon-core's sh scripts; there is no
# setup.bash without colcon-bash) prepends PYTHONPATH=<prefix>/lib/python3.X/site-packages and
# AMENT_PREFIX_PATH=<prefix>. The venv's editable gpv_pose stays on sys.path behind PYTHONPATH.
set +u
# shellcheck disable=SC1091
. "$WS/install/setup.sh" || { set -u; fatal "sourcing $WS/install/setup.sh failed"; }
set -u
case ":${PYTHONPATH:-}:" in
  *":$SITE:"*) pass "install/setup.sh sourced: PYTHONPATH has the install space's site-packages" ;;
  *) fail "install/setup.sh did not put $SITE on PYTHONPATH (PYTHONPATH=${PYTHONPATH:-})" ;;
esac
case ":${AMENT_PREFIX_PATH:-}:" in
  *":$PREFIX:"*) pass "install/setup.sh sourced: AMENT_PREFIX_PATH has $PREFIX" ;;
  *) fail "install/setup.sh did not put $PREFIX on AMENT_PREFIX_PATH" ;;
esac

NODE_LOG="$TMP/node.log"
: >"$NODE_LOG"
t=$SECONDS
# env --default-signal=INT: bash starts background jobs with SIGINT ignored, which Python keeps.
# env -C: the node's working directory is TMP (not the repository).
# PYTHONVERBOSE=1: the process logs the file each module comes from (checked below).
# env execs the node, so $! is the node's own pid (the one SIGINT goes to).
env -C "$TMP" --default-signal=INT PYTHONVERBOSE=1 "$NODE" \
  --ros-args --params-file "$PREFIX/share/gpv_pose/config/gpv_pose.yaml" >"$NODE_LOG" 2>&1 &
NODE_PID=$!
READY=0
while [ $((SECONDS - t)) -lt "$READY_TIMEOUT_S" ]; do
  if grep -q "\[gpv_pose\]: ready:" "$NODE_LOG"; then READY=1; break; fi
  kill -0 "$NODE_PID" 2>/dev/null || break
  sleep 0.5
done
if [ "$READY" = 1 ]; then
  pass "node started from the install space and logged ready ($((SECONDS - t)) s," \
    "ROS_DOMAIN_ID=$ROS_DOMAIN_ID): $(grep -m 1 -o "ready: model [^,]*" "$NODE_LOG")"
elif kill -0 "$NODE_PID" 2>/dev/null; then
  fatal "node did not log 'ready:' within ${READY_TIMEOUT_S} s" "$NODE_LOG"
else
  wait "$NODE_PID" && rc=0 || rc=$?
  NODE_PID=""
  fatal "node exited (code $rc) before logging 'ready:'" "$NODE_LOG"
fi

# Which files the gpv_pose modules were loaded from ("# code object from PATH" lines).
LOADED="$(grep -o -E "code object from '?[^' ]*/(gpv_pose_core|gpv_pose_ros|msg_adapters)/[^' ]*" \
  "$NODE_LOG" | sed -E "s/^code object from '?//" | sort -u || true)"
OUTSIDE="$(printf '%s\n' "$LOADED" | grep -v -F "$SITE/" | grep -v '^$' || true)"
CMDLINE="$(tr '\0' ' ' <"/proc/$NODE_PID/cmdline" 2>/dev/null || true)"
if [[ "$CMDLINE" == *" $NODE "* ]]; then
  pass "process $NODE_PID is the install-space script: ${CMDLINE%% --ros-args*}"
else
  fail "process $NODE_PID is not $NODE (command line: $CMDLINE)"
fi
if printf '%s\n' "$LOADED" | grep -q -F "$SITE/gpv_pose_ros/node/pose_node.py" \
    && [ -z "$OUTSIDE" ]; then
  pass "node runs the install-space copy: $(printf '%s\n' "$LOADED" | grep -c .) gpv_pose" \
    "modules, all from ${SITE#"$WS/"}"
else
  fail "node did not run the install-space modules (expected under $SITE): " \
    "$(printf '%s\n' "${OUTSIDE:-no gpv_pose_ros/node/pose_node.py in the import log}" | head -n 5)"
fi
if grep -q "not built at install" "$NODE_LOG"; then
  fail "the node compiled native kernels at first use: $(grep -m 1 "not built at install" "$NODE_LOG")"
else
  pass "the node compiled nothing at first use (kernels from the install space)"
fi
if grep -q -E "XMLPARSER|Problem loading XML" "$NODE_LOG"; then
  fail "Fast DDS could not load $FASTRTPS_DEFAULT_PROFILES_FILE:" \
    "$(grep -m 1 -E "XMLPARSER|Problem loading XML" "$NODE_LOG" | sed 's/\x1b\[[0-9;]*m//g')"
else
  pass "Fast DDS loaded the installed profile without an error"
fi

kill -INT "$NODE_PID"
t=$SECONDS
while kill -0 "$NODE_PID" 2>/dev/null && [ $((SECONDS - t)) -lt 30 ]; do sleep 0.2; done
if kill -0 "$NODE_PID" 2>/dev/null; then
  fatal "node still running 30 s after SIGINT" "$NODE_LOG"
fi
wait "$NODE_PID" && rc=0 || rc=$?
NODE_PID=""
if [ "$rc" = 0 ] && ! grep -q "^Traceback" "$NODE_LOG"; then
  pass "node stopped by SIGINT and exited cleanly (code 0, $((SECONDS - t)) s)"
else
  fail "node did not exit cleanly after SIGINT (code $rc$(grep -q "^Traceback" "$NODE_LOG" && echo ', traceback in its log'))"
  grep -v -E "^(#|import |Processing |Adding directory)" "$NODE_LOG" | tail -n 30
fi

finish
