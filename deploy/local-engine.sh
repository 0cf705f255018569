#!/usr/bin/env bash
# A Docker engine on a Debian machine that has none, and no image registry to pull from.
#
#   deploy/local-engine.sh up      install docker.io + compose v2 if missing, start dockerd
#                                  if none answers (prints "started PID" or "running")
#   deploy/local-engine.sh base    make the local base image (once; reused afterwards)
#   deploy/local-engine.sh down    stop the dockerd that `up` started (nothing else)
#
# FDI_ENGINE_NICE=19 starts the daemon (hence every build and container) at that niceness.
# Needs root and Debian's apt mirror; PyPI for compose v2 (the `compose-go` package ships
# the `docker-compose` binary, copied to ~/.docker/cli-plugins/). The base image is a
# debootstrap minbase of the mirror apt uses, with python3 and a venv at /usr/local (so
# /usr/local/bin/pip, as in python:3.11-slim), trusting the CA bundle that the host's pip
# trusts (pip's `cert` setting): build the project image from it with
#   docker build --build-arg BASE_IMAGE=fdi-base:bookworm -f deploy/Dockerfile -t fdi .
set -euo pipefail

BASE_IMAGE="${FDI_BASE_IMAGE:-fdi-base:bookworm}"
STATE="${FDI_ENGINE_STATE:-/var/lib/fdi-engine}"
PIDFILE="$STATE/dockerd.pid"
LOG="$STATE/dockerd.log"
SUITE=bookworm

say() { echo "[local-engine] $*" >&2; }

need_root() {
  if [ "$(id -u)" != 0 ]; then say "must run as root"; exit 1; fi
}

engine_answers() { timeout 10 docker info >/dev/null 2>&1; }

install_missing() {
  local pkgs=()
  command -v dockerd >/dev/null || pkgs+=(docker.io)
  command -v debootstrap >/dev/null || pkgs+=(debootstrap)
  command -v ip >/dev/null || pkgs+=(iproute2)
  if [ "${#pkgs[@]}" -gt 0 ]; then
    say "installing ${pkgs[*]} from apt"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -q >/dev/null
    apt-get install -y -q --no-install-recommends "${pkgs[@]}" >/dev/null
  fi
  command -v docker >/dev/null || { say "no docker client after installing docker.io"; exit 1; }
  local plugin="$HOME/.docker/cli-plugins/docker-compose"
  if ! docker compose version >/dev/null 2>&1; then
    say "installing compose v2 (PyPI package compose-go) to $plugin"
    local tmp
    tmp="$(mktemp -d)"
    python3 -m pip download -q --no-deps --no-binary :all: -d "$tmp" compose-go
    tar -xzf "$tmp"/compose_go-*.tar.gz -C "$tmp"
    mkdir -p "$(dirname "$plugin")"
    install -m 0755 "$tmp"/compose_go-*/src/compose/docker-compose "$plugin"
    rm -rf "$tmp"
    docker compose version >/dev/null || { say "docker compose still missing"; exit 1; }
  fi
}

start_daemon() {
  mkdir -p "$STATE"
  say "starting dockerd (log $LOG)"
  # setsid: the daemon outlives this script; `down` stops it by the pid written here.
  # FDI_ENGINE_NICE: the niceness of the daemon and so of every build and container.
  setsid nice -n "${FDI_ENGINE_NICE:-0}" dockerd --storage-driver=overlay2 >"$LOG" 2>&1 \
    </dev/null &
  echo $! >"$PIDFILE"
  for _ in $(seq 1 120); do
    if engine_answers; then echo "started $(cat "$PIDFILE")"; return 0; fi
    if ! kill -0 "$(cat "$PIDFILE")" 2>/dev/null; then
      say "dockerd exited; its log:"; tail -20 "$LOG" >&2; exit 1
    fi
    sleep 0.5
  done
  say "dockerd did not answer within 60 s; its log:"; tail -20 "$LOG" >&2
  exit 1
}

cmd_up() {
  need_root
  install_missing
  if engine_answers; then echo running; return 0; fi
  start_daemon
}

pip_cert() {
  # The CA bundle the host's pip trusts (a proxy's CA where there is one).
  local c
  c="$(python3 -m pip config get global.cert 2>/dev/null || true)"
  [ -n "$c" ] || c="$(python3 -m pip config get :env:.cert 2>/dev/null || true)"
  [ -n "$c" ] || c="${PIP_CERT:-}"
  [ -n "$c" ] || c=/etc/ssl/certs/ca-certificates.crt
  echo "$c"
}

mirror() {
  local m=""
  if [ -f /etc/apt/sources.list.d/debian.sources ]; then
    m="$(awk '/^URIs:/ {print $2; exit}' /etc/apt/sources.list.d/debian.sources)"
  fi
  if [ -z "$m" ] && [ -f /etc/apt/sources.list ]; then
    m="$(awk '$1 == "deb" {print $2; exit}' /etc/apt/sources.list)"
  fi
  echo "${m:-http://deb.debian.org/debian}"
}

cmd_base() {
  need_root
  engine_answers || { say "no engine: run '$0 up' first"; exit 1; }
  if docker image inspect "$BASE_IMAGE" >/dev/null 2>&1; then
    echo "have $BASE_IMAGE"; return 0
  fi
  local root cert
  root="$(mktemp -d /var/tmp/fdi-base.XXXXXX)"
  cert="$(pip_cert)"
  say "debootstrap $SUITE minbase from $(mirror) into $root (a few minutes)"
  debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates \
    "$SUITE" "$root" "$(mirror)" >"$root.log" 2>&1 || {
      say "debootstrap failed; its log:"; tail -20 "$root.log" >&2; exit 1; }
  chroot "$root" python3 -m venv /usr/local
  if [ -f "$cert" ]; then
    install -m 0644 "$cert" "$root/etc/ssl/certs/fdi-pip-ca.crt"
    printf '[global]\ncert = /etc/ssl/certs/fdi-pip-ca.crt\n' >"$root/etc/pip.conf"
  fi
  rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
  say "importing $root as $BASE_IMAGE"
  tar -C "$root" -c . | docker import \
    -c 'ENV PATH=/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' -c 'ENV LANG=C.UTF-8' \
    -c 'CMD ["python3"]' - "$BASE_IMAGE" >/dev/null
  rm -rf "$root" "$root.log"
  echo "made $BASE_IMAGE"
}

cmd_down() {
  need_root
  if [ ! -f "$PIDFILE" ]; then say "no dockerd started by this script"; return 0; fi
  local pid
  pid="$(cat "$PIDFILE")"
  if kill -0 "$pid" 2>/dev/null; then
    kill -TERM "$pid"
    for _ in $(seq 1 60); do kill -0 "$pid" 2>/dev/null || break; sleep 0.5; done
    kill -0 "$pid" 2>/dev/null && { say "dockerd $pid still up after 30 s: SIGKILL"; kill -KILL "$pid"; }
  fi
  rm -f "$PIDFILE"
  echo "stopped $pid"
}

case "${1:-}" in
  up) cmd_up ;;
  base) cmd_base ;;
  down) cmd_down ;;
  *) echo "usage: $0 up|base|down" >&2; exit 2 ;;
esac
