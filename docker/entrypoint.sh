#!/usr/bin/env bash
# Container entry point: the project's environment (venv, AMENT_PREFIX_PATH, ...), then the command.
set -euo pipefail
# shellcheck disable=SC1091
source /opt/mgncs/scripts/env.sh
for d in "${ROS_LOG_DIR:-}" "${ROS_HOME:-}"; do [[ -z "$d" ]] || mkdir -p "$d"; done
exec "$@"
