#!/usr/bin/env bash
# A private Docker engine for this work tree (when no engine is running): its own data root and socket
# under build/docker, so images built by `make image` stay cached between runs and nothing touches a
# system engine.
#   scripts/docker-engine.sh start    install docker.io if missing (root), start dockerd; prints DOCKER_HOST
#   scripts/docker-engine.sh stop     stop the engine this script started
#   scripts/docker-engine.sh host     print the DOCKER_HOST to use (the running engine's, or the private one)
# An engine already answering on $DOCKER_HOST (or the default socket) is used as it is.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
DIR="$ROOT/build/docker"
SOCK="$DIR/docker.sock"
PRIVATE="unix://$SOCK"

answers() { DOCKER_HOST="$1" timeout 10 docker version --format '{{.Server.Version}}' >/dev/null 2>&1; }

existing() {  # an engine the user already runs
  if [[ -n "${DOCKER_HOST:-}" && "$DOCKER_HOST" != "$PRIVATE" ]] && answers "$DOCKER_HOST"; then echo "$DOCKER_HOST"; return 0; fi
  if [[ -S /var/run/docker.sock ]] && answers unix:///var/run/docker.sock; then echo unix:///var/run/docker.sock; return 0; fi
  return 1
}

case "${1:-}" in
  host)
    existing || echo "$PRIVATE" ;;
  start)
    if existing; then exit 0; fi
    if answers "$PRIVATE"; then echo "$PRIVATE"; exit 0; fi
    if ! command -v dockerd >/dev/null; then
      [[ $(id -u) == 0 ]] || { echo "docker-engine: dockerd is missing and installing docker.io needs root" >&2; exit 1; }
      mkdir -p "$ROOT/build"
      log="$ROOT/build/docker-install.log"
      # a fresh machine may have no package lists yet: update once if the first attempt fails
      DEBIAN_FRONTEND=noninteractive apt-get install -y -q docker.io >"$log" 2>&1 \
        || { apt-get update -q >>"$log" 2>&1 && DEBIAN_FRONTEND=noninteractive apt-get install -y -q docker.io >>"$log" 2>&1; } \
        || { tail -20 "$log" >&2; exit 1; }
    fi
    [[ $(id -u) == 0 ]] || { echo "docker-engine: starting dockerd needs root" >&2; exit 1; }
    mkdir -p "$DIR/root" "$DIR/exec"
    # The engine's own containerd, state and pid file under build/docker; no default bridge (the runs make
    # their own network), no iptables rules on this machine; real-time runtime for the containers whose
    # nodes ask for SCHED_FIFO (cgroup v1 RT group scheduling gives containers none by default).
    setsid dockerd --data-root "$DIR/root" --exec-root "$DIR/exec" --pidfile "$DIR/dockerd.pid" \
      --host "$PRIVATE" --bridge none --iptables=false --ip6tables=false --cpu-rt-runtime 950000 \
      --containerd-namespace mgncs --containerd-plugins-namespace mgncs-plugins \
      >"$DIR/dockerd.log" 2>&1 </dev/null &
    for _ in $(seq 120); do
      if answers "$PRIVATE"; then echo "$PRIVATE"; exit 0; fi
      sleep 0.5
    done
    echo "docker-engine: dockerd did not answer on $SOCK within 60 s; see $DIR/dockerd.log" >&2
    tail -20 "$DIR/dockerd.log" >&2
    exit 1 ;;
  stop)
    if [[ -f "$DIR/dockerd.pid" ]]; then
      pid=$(cat "$DIR/dockerd.pid")
      kill "$pid" 2>/dev/null || true
      for _ in $(seq 60); do kill -0 "$pid" 2>/dev/null || break; sleep 0.5; done
      rm -f "$DIR/dockerd.pid"
    fi ;;
  *)
    echo "usage: scripts/docker-engine.sh start|stop|host" >&2; exit 2 ;;
esac
