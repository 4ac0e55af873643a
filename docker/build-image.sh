#!/usr/bin/env bash
# Build the node image mgncs/node from a staged build context (only what the image needs: ~150 MB of
# wheels and the sources, not the host's .venv), so it works with the legacy builder and BuildKit alike.
#   docker/build-image.sh [IMAGE_TAG] [extra docker build args...]
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
TAG="${1:-mgncs/node:latest}"
shift || true
[[ -d "$ROOT/docker/wheelhouse" ]] || { echo "docker/wheelhouse is missing: run docker/make-wheelhouse.sh" >&2; exit 1; }
CTX="$(mktemp -d /tmp/mgncs-docker-ctx.XXXXXX)"
trap 'rm -rf "$CTX"' EXIT
mkdir -p "$CTX/docker" "$CTX/ros_ws"
cp "$ROOT"/requirements.txt "$ROOT"/requirements-andes.txt "$ROOT"/pyproject.toml "$CTX/"
cp -r "$ROOT/scripts" "$CTX/scripts"
cp -r "$ROOT/ros_ws/src" "$CTX/ros_ws/src"
cp -r "$ROOT/docker/wheelhouse" "$ROOT/docker/entrypoint.sh" "$ROOT/docker/Dockerfile" "$CTX/docker/"
find "$CTX" -name __pycache__ -prune -exec rm -rf {} + -o -name '*.egg-info' -prune -exec rm -rf {} +
# No network in the build: everything comes from the base image and the wheelhouse.
docker build --network none -f "$CTX/docker/Dockerfile" -t "$TAG" "$@" "$CTX"
