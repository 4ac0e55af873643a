#!/usr/bin/env bash
# The main job on the built-in default case (after set-up): see README.md.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
scripts/setup.sh
# shellcheck source=/dev/null
source scripts/env.sh
exec mgncs demo --out "${MGNCS_DEMO_OUT:-out/demo}" "$@"
