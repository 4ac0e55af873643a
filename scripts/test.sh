#!/usr/bin/env bash
# mgncs test command: set-up (idempotent), lint, then every test (slow and ros ones included).
#   scripts/test.sh [pytest args...]     e.g. scripts/test.sh -x -k roundtrip
# Exits 0 only if tests ran and all passed (pytest's "no tests collected", exit 5, is a failure).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

echo "[test] == set-up"
MGNCS_SETUP_TEST_TOOLS=1 "$ROOT/scripts/setup.sh"

# shellcheck source=scripts/env.sh
source "$ROOT/scripts/env.sh"
# Logs of this run stay out of ~/.ros and out of the previous runs' logs.
export ROS_LOG_DIR="$ROOT/build/test_ros_log"
rm -rf "$ROS_LOG_DIR"; mkdir -p "$ROS_LOG_DIR"
# Start of the ROS_DOMAIN_ID search for this run. tests/ros/conftest.py locks every id it hands
# out (one for the pytest process, exported as ROS_DOMAIN_ID, and one per test using ros_env),
# so concurrent runs on this host never share a domain.
export MGNCS_ROS_DOMAIN_BASE=$(( ($$ + RANDOM) % 101 ))
export MPLBACKEND=Agg   # no display on CI

# The whole suite includes the container tests (tests/ros/test_graph_containers.py): as root, start a
# Docker engine if none runs and build the node image now, in the background at the lowest CPU priority,
# so that the minutes of a cold build overlap the tests before it; the test then waits for it.
engine_started=0
if (($# == 0)) && [[ $(id -u) -eq 0 ]]; then
  if ! DOCKER_HOST="$(scripts/docker-engine.sh host)" docker version >/dev/null 2>&1; then engine_started=1; fi
  if DOCKER_HOST="$(scripts/docker-engine.sh start)"; then
    export DOCKER_HOST
    mkdir -p build/docker
    echo "[test] == building the node image in the background (log: build/docker/prebuild.log)"
    nice -n 19 mgncs image >build/docker/prebuild.log 2>&1 &
    prebuild=$!
  fi
fi
finish() {
  if [[ -n "${prebuild:-}" ]]; then kill "$prebuild" 2>/dev/null || true; fi
  if ((engine_started)); then scripts/docker-engine.sh stop; fi
}
trap finish EXIT

# Lint and tests both run, so one report shows every problem; either failing fails the run.
echo "[test] == ruff check"
set +e
ruff check .
ruff_rc=$?

echo "[test] == pytest (ROS domain base $MGNCS_ROS_DOMAIN_BASE)"
python -m pytest --durations=15 "$@"
rc=$?
set -e
case "$rc" in
  0) ;;
  5) echo "[test] FAILED: pytest collected no tests" >&2; rc=1 ;;
  *) echo "[test] FAILED: pytest exit code $rc" >&2 ;;
esac
if ((ruff_rc != 0)); then
  echo "[test] FAILED: ruff check found problems (exit $ruff_rc)" >&2
  ((rc != 0)) || rc=1
fi
((rc != 0)) || echo "[test] OK: lint clean, all tests passed"
exit "$rc"
