#!/usr/bin/env bash
# Every figure of docs/performance.md, in one run, on one machine:
#
#   bash loadtests/figures.sh            # results under target/perf/<time>/
#   THREADS=2 bash loadtests/figures.sh  # libtorch threads of server and in-process runs
#
# Starts release servers on free 127.0.0.1 ports, runs bounded loads
# (each at most DURATION seconds), and prints the figures table
# (loadtests/figures.py). Takes about 12 minutes on the 2-core VM.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
# shellcheck source=scripts/env.sh
. scripts/env.sh
cargo build --release -q -p adawam-server --bin adawam -p adawam-loadtests --bin adawam-load
# The server's own default (--torch-threads 0): half the cores, at least one.
THREADS="${THREADS:-$(( $(nproc) / 2 > 0 ? $(nproc) / 2 : 1 ))}"
DURATION="${DURATION:-15}"
OUT="${OUT:-target/perf/$(date -u +%Y%m%dT%H%M%SZ)}"
mkdir -p "$OUT"
LOAD=target/release/adawam-load
# shellcheck source=loadtests/server.sh
. loadtests/server.sh

load() { # label, then run flags
  local label="$1"; shift
  echo "== $label" >&2
  "$LOAD" run --quiet --label "$label" --metrics-url "$HTTP" --duration-secs "$DURATION" \
    --max-requests 100000 --out "$OUT/$label" "$@" >&2
}

# The in-process references, run before the server loads and again after
# them (figures.py averages the two), so that a drift of the shared machine
# over the ~10 minutes shows in both sides of a ratio alike.
inprocess_refs() { # suffix
  echo "== in-process references (threads=$THREADS)$1" >&2
  for b in 1 8 16 32; do
    "$LOAD" in-process --batch "$b" --seconds "$DURATION" --torch-threads "$THREADS" --out "$OUT/inproc_b$b$1.json" >&2
  done
  # The added-latency reference: one step at the low-load robot's 10 Hz.
  "$LOAD" in-process --batch 1 --control-hz 10 --seconds "$DURATION" --torch-threads "$THREADS" \
    --out "$OUT/inproc_b1_10hz$1.json" >&2
  for f in 0.1 0.25 1.0; do
    "$LOAD" in-process --batch 32 --vr-fraction "$f" --seconds "$DURATION" --torch-threads "$THREADS" \
      --out "$OUT/inproc_b32_vr$f$1.json" >&2
  done
}
inprocess_refs ""

start_server --torch-threads "$THREADS" --openpi-mode action_only
# Batching gain and serving overhead: saturating closed loops, action-only.
for n in 1 16 32; do
  load "sat_grpc_$n" --target grpc --url "$GRPC" --sessions "$n" --mode action_only
done
load sat_http_32 --target http --url "$HTTP" --sessions 32 --mode action_only
load sat_openpi_32 --target openpi --url "$OPENPI" --sessions 32
# Added latency: one robot at 10 Hz (one action per request), low load.
load low_grpc --target grpc --url "$GRPC" --sessions 1 --control-hz 10 --execute-actions 1 --mode action_only
load low_http --target http --url "$HTTP" --sessions 1 --control-hz 10 --execute-actions 1 --mode action_only
# Adaptive saving: compute per chunk at <VR> fractions, 32 saturating robots.
# --mix request: every robot spreads its own requests over an action-only and
# a dreaming session, so the fraction of chunks that dream is exact (a mix
# over sessions fires less, because the dreaming robots are slower).
load vr_0.1 --target grpc --url "$GRPC" --sessions 32 --mix request --mode action_only@9 --mode forced:tr=0,vr=1@1
load vr_0.25 --target grpc --url "$GRPC" --sessions 32 --mix request --mode action_only@3 --mode forced:tr=0,vr=1@1
load vr_1.0 --target grpc --url "$GRPC" --sessions 32 --mode forced:tr=0,vr=1
# Isolation at the same executor utilisation (Poisson loads at about 60% of
# saturation): all action-only at 60% of the action-only saturation
# throughput, and 25% of sessions dreaming at the rate that costs the same
# executor time, a dreaming chunk costing what the saturation runs measured
# (action-only chunks/s ÷ always-visual chunks/s).
read -r RATE MIXED_RATE < <(python3 -c "
import json
t = lambda l: json.load(open('$OUT/' + l + '/summary.json'))['throughput']
rate = 0.6 * t('sat_grpc_32')
cost = t('sat_grpc_32') / t('vr_1.0')
print(round(rate, 1), round(rate / (0.75 + 0.25 * cost), 1))")
load iso_action_only --target grpc --url "$GRPC" --pattern open --rate "$RATE" --sessions 64 --mode action_only
load iso_mixed --target grpc --url "$GRPC" --pattern open --rate "$MIXED_RATE" --sessions 64 \
  --mode action_only@48 --mode forced:tr=0,vr=1@16
stop_server
inprocess_refs "_after"

# Memory: RSS per active session and for 10,000 idle ones.
start_server --torch-threads "$THREADS" --max-sessions 20000 --max-sessions-per-key 20000
echo "== memory" >&2
"$LOAD" memory --url "$HTTP" --pid "$SERVER_PID" --active 200 --idle 10000 --out "$OUT/memory.json" >&2
stop_server

python3 loadtests/figures.py "$OUT"
