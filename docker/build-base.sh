#!/usr/bin/env bash
# Build the local base image mgncs/debian-bookworm:base from a Debian 12 rootfs (no registry needed).
# Needs root, debootstrap and a reachable Debian mirror (or a local one: MIRROR=file:///srv/debian).
#   sudo docker/build-base.sh [IMAGE_TAG]
set -euo pipefail
TAG="${1:-mgncs/debian-bookworm:base}"
MIRROR="${MIRROR:-http://deb.debian.org/debian}"
ROOTFS="$(mktemp -d /tmp/mgncs-rootfs.XXXXXX)"
trap 'rm -rf "$ROOTFS"' EXIT
command -v debootstrap >/dev/null || apt-get install -y debootstrap
# What scripts/setup.sh needs: CPython 3.11 with venv, cmake >= 3.20, a C/C++ compiler, make.
debootstrap --variant=minbase \
  --include=python3,python3-venv,python3-dev,cmake,make,gcc,g++,ca-certificates,procps,iproute2 \
  bookworm "$ROOTFS" "$MIRROR"
chroot "$ROOTFS" apt-get clean
rm -rf "$ROOTFS"/var/lib/apt/lists/*
tar -C "$ROOTFS" -c . | docker import \
  --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
  --change 'CMD ["/bin/bash"]' - "$TAG"
docker image ls "$TAG"
