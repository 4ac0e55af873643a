#!/usr/bin/env bash
# Run a scenario with one container per node (docker-compose.yml) and summarise it, all inside the image.
#   docker/compose-run.sh SCENARIO [mgncs run options, e.g. --clock realtime --rate 1]
# SCENARIO: a built-in name or a .yaml file. Results: $MGNCS_RUN_DIR (default docker/run).
# The recorder is stopped (SIGINT: it drains and writes its footer) only after the plant has finished;
# `docker-compose up --abort-on-container-exit` would stop it at the first participant's exit.
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
SCENARIO="${1:?usage: docker/compose-run.sh SCENARIO [mgncs run options]}"
shift
RUN_DIR="${MGNCS_RUN_DIR:-$HERE/run}"
mkdir -p "$RUN_DIR"
RUN_DIR="$(cd "$RUN_DIR" && pwd)"
export MGNCS_RUN_DIR="$RUN_DIR"
IMAGE="${MGNCS_IMAGE:-mgncs/node:latest}"
DC=(docker-compose -f "$HERE/docker-compose.yml")
find "$RUN_DIR" -mindepth 1 -delete
if [[ -f "$SCENARIO" ]]; then
  cp "$SCENARIO" "$RUN_DIR/scenario_input.yaml"
  SCENARIO=/run/mgncs/scenario_input.yaml
fi
in_image() { docker run --rm --network none -v "$RUN_DIR:/run/mgncs" "$IMAGE" "$@"; }
in_image mgncs run "$SCENARIO" --out /run/mgncs --prepare-only "$@" >/dev/null
"${DC[@]}" up -d
rc=$(docker wait "$("${DC[@]}" ps -q plant)")
"${DC[@]}" stop -t 30 recorder >/dev/null
"${DC[@]}" logs --no-color >"$RUN_DIR/compose.log" 2>&1 || true
"${DC[@]}" down >/dev/null
echo "plant exit status $rc; logs in $RUN_DIR/compose.log"
in_image mgncs run "$SCENARIO" --out /run/mgncs --summarise "$@"
exit "$rc"
