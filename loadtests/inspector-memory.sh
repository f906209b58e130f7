#!/usr/bin/env bash
# The inspector's memory: the same sessions, stepped past a full ring, on a
# server with the inspector at its defaults and on one with --no-inspector.
#
#   bash loadtests/inspector-memory.sh     # results under target/perf/inspector-<time>/
#
# Each active session runs every chunk with <TR> and <VR> (forced), so 1 in
# 10 of its steps carries sampled dream and camera frames: the ring's worst
# case at the default --inspector-dream-every. Prints both measurements.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
# shellcheck source=scripts/env.sh
. scripts/env.sh
cargo build --release -q -p adawam-server --bin adawam -p adawam-loadtests --bin adawam-load
ACTIVE="${ACTIVE:-16}"
STEPS="${STEPS:-140}"
OUT="${OUT:-target/perf/inspector-$(date -u +%Y%m%dT%H%M%SZ)}"
mkdir -p "$OUT"
# shellcheck source=loadtests/server.sh
. loadtests/server.sh
for variant in on off; do
  flags=()
  [ "$variant" = off ] && flags=(--no-inspector)
  start_server --torch-threads 1 "${flags[@]}"
  echo "== inspector $variant: $ACTIVE sessions x $STEPS steps" >&2
  target/release/adawam-load memory --url "$HTTP" --pid "$SERVER_PID" --active "$ACTIVE" \
    --steps "$STEPS" --idle 0 --out "$OUT/memory_$variant.json" >&2
  stop_server
done
python3 - "$OUT" <<'PY'
import json, sys
d = sys.argv[1]
on, off = (json.load(open(f"{d}/memory_{v}.json")) for v in ("on", "off"))
n = on["active"]
print(f"| | inspector on | --no-inspector |")
print(f"|---|---|---|")
print(f"| RSS per active session ({on['steps']} steps) | {on['per_active_kib']:.0f} KiB | {off['per_active_kib']:.0f} KiB |")
print(f"| adawam_inspector_bytes, per session | {on['inspector_bytes'] / n / 1024:.0f} KiB | {off['inspector_bytes'] / n / 1024:.0f} KiB |")
PY
