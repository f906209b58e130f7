#!/usr/bin/env bash
# The serving overhead, alternated: TRIALS times, the in-process step at
# B=16 and B=32 (action-only), then 32 saturating gRPC robots on a release
# server that stays up (action-only), DURATION seconds each; prints each
# trial's ratio (server chunks/s ÷ the better in-process batch, as
# figures.sh takes it) and the ratio of the medians.
#
#   bash loadtests/overhead.sh            # TRIALS=3 DURATION=15: about 3 minutes
#
# Results under target/perf/overhead-<time>/.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
. scripts/env.sh >/dev/null 2>&1
cargo build --release -q -p adawam-server --bin adawam -p adawam-loadtests --bin adawam-load
TRIALS="${TRIALS:-3}"
DURATION="${DURATION:-15}"
LOAD=target/release/adawam-load
OUT="${OUT:-target/perf/overhead-$(date -u +%H%M%S)}"
mkdir -p "$OUT"
# shellcheck source=loadtests/server.sh
. loadtests/server.sh
start_server --torch-threads 1 --openpi-mode action_only
# Warm the server's sessions and caches once.
"$LOAD" run --quiet --label warm --metrics-url "$HTTP" --duration-secs 5 --max-requests 100000 \
  --out "$OUT/warm" --target grpc --url "$GRPC" --sessions 32 --mode action_only > /dev/null 2>&1
for i in $(seq 1 "$TRIALS"); do
  for b in 16 32; do
    "$LOAD" in-process --batch "$b" --seconds "$DURATION" --torch-threads 1 --out "$OUT/inproc_b${b}_$i.json" > /dev/null 2>&1
  done
  "$LOAD" run --quiet --label "sat_$i" --metrics-url "$HTTP" --duration-secs "$DURATION" --max-requests 100000 \
    --out "$OUT/sat_$i" --target grpc --url "$GRPC" --sessions 32 --mode action_only > /dev/null 2>&1
done
stop_server
python3 - "$OUT" "$TRIALS" <<'PY'
import json, statistics, sys
d, n = sys.argv[1], int(sys.argv[2])
srv, ref = [], []
for i in range(1, n + 1):
    s = json.load(open(f"{d}/sat_{i}/summary.json"))["throughput"]
    r = max(json.load(open(f"{d}/inproc_b{b}_{i}.json"))["chunks_per_s"] for b in (16, 32))
    srv.append(s); ref.append(r)
    print(f"trial {i}: server {s:.1f} chunks/s ÷ in-process {r:.1f} = {s / r:.3f}")
print(f"medians: {statistics.median(srv):.1f} ÷ {statistics.median(ref):.1f} = "
      f"{statistics.median(srv) / statistics.median(ref):.3f}")
PY
