#!/usr/bin/env bash
# Fill docker/wheelhouse with every wheel the image installs (run once where PyPI is reachable, with the
# same CPython 3.11 / manylinux platform as the image). Sdists (empy) are built into wheels here, and
# the build backends pip needs offline (setuptools, wheel) are added.
#   docker/make-wheelhouse.sh
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
WH="$ROOT/docker/wheelhouse"
PY="${PY:-python3.11}"
mkdir -p "$WH"
"$PY" -m pip wheel --wheel-dir "$WH" -r "$ROOT/requirements.txt"
"$PY" -m pip download --dest "$WH" --only-binary=:all: setuptools wheel pip
ls "$WH" | wc -l
