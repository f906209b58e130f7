#!/usr/bin/env bash
# System packages the tests need, from Debian's archive, installed once:
#   redis-server  the shared session store of the failover tests;
#   promtool      (package prometheus) checks deploy/monitoring;
#   DejaVu Sans   (fonts-dejavu-core) the font of every PNG figure;
#   Node.js, npm  build the inspector page (server/api/build.rs bundles ui/);
#   chromium      the inspector's browser tests (Playwright drives it).
# kubectl (for `kubectl kustomize`) comes with this project's machine image.
# Idempotent: installs only what is missing. Needs root (or sudo) for apt-get.
# `--build`: only what building the server needs (Node.js and npm).
set -euo pipefail
missing=()
command -v node >/dev/null 2>&1 || missing+=(nodejs)
command -v npm >/dev/null 2>&1 || missing+=(npm)
if [ "${1:-}" != "--build" ]; then
  command -v redis-server >/dev/null 2>&1 || missing+=(redis-server)
  command -v promtool >/dev/null 2>&1 || missing+=(prometheus)
  [ -f /usr/share/fonts/truetype/dejavu/DejaVuSans.ttf ] || missing+=(fonts-dejavu-core)
  [ -x /usr/bin/chromium ] || missing+=(chromium)
fi
if [ ${#missing[@]} -gt 0 ]; then
  sudo=""
  if [ "$(id -u)" -ne 0 ]; then
    command -v sudo >/dev/null 2>&1 || {
      echo "system-deps: need ${missing[*]}; run as root or install them: apt-get install ${missing[*]}" >&2
      exit 1
    }
    sudo="sudo"
  fi
  echo "system-deps: installing ${missing[*]} (apt-get)" >&2
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi
[ "${1:-}" = "--build" ] && exit 0
command -v kubectl >/dev/null 2>&1 || {
  echo "system-deps: kubectl is missing (it renders deploy/k8s with its built-in kustomize)" >&2
  exit 1
}
