#!/usr/bin/env bash
# Soak: a real server at 70% of its measured capacity for 30 minutes,
# reporting errors and the server's RSS over time. Not part of CI.
#
#   loadtests/soak.sh                       # 30 min, HTTP, adaptive robots
#   SOAK_SECS=600 SOAK_TARGET=grpc loadtests/soak.sh
#
# Settings (environment): SOAK_SECS (1800), SOAK_WINDOW (60 s per load run),
# SOAK_FRACTION (0.7 of capacity), SOAK_TARGET (http | grpc | openpi),
# SOAK_MODE (adaptive), SOAK_SESSIONS (32), OUT (target/soak).
#
# It builds the release binaries, starts `adawam serve` on free local ports,
# measures capacity with a closed loop (robots that ask again at once), then
# offers SOAK_FRACTION of it as Poisson arrivals in windows of SOAK_WINDOW
# seconds until SOAK_SECS have passed. After each window it appends a row to
# $OUT/soak.csv: elapsed seconds, requests, ok, errors by code, p50/p99
# latency, the server's RSS and its active sessions. At the end it prints
# the totals and the RSS drift (last window against the first), and exits
# non-zero if any request failed or the server died.
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=scripts/env.sh
source scripts/env.sh >/dev/null
SECS="${SOAK_SECS:-1800}"; WINDOW="${SOAK_WINDOW:-60}"; FRACTION="${SOAK_FRACTION:-0.7}"
TARGET="${SOAK_TARGET:-http}"; MODE="${SOAK_MODE:-adaptive}"; SESSIONS="${SOAK_SESSIONS:-32}"
OUT="${OUT:-target/soak}"
mkdir -p "$OUT"
cargo build --release --quiet -p adawam-server -p adawam-loadtests
BIN=target/release
"$BIN/adawam" serve --host 127.0.0.1 --http-port 0 --grpc-port 0 --openpi-port 0 \
  > "$OUT/server.stdout" 2> "$OUT/server.log" &
PID=$!
trap 'kill $PID 2>/dev/null; wait $PID 2>/dev/null || true' EXIT
for _ in $(seq 600); do
  grep -q listening "$OUT/server.stdout" 2>/dev/null && break
  kill -0 $PID 2>/dev/null || { cat "$OUT/server.log" >&2; exit 1; }
  sleep 0.1
done
addr() { sed -n "s/.* $1=\([^ ]*\).*/\1/p" "$OUT/server.stdout"; }
HTTP="http://$(addr http)"
case "$TARGET" in
  http) URL="$HTTP" ;; grpc) URL="http://$(addr grpc)" ;; openpi) URL="ws://$(addr openpi)" ;;
  *) echo "SOAK_TARGET: http, grpc or openpi" >&2; exit 2 ;;
esac
rss() { awk '/VmRSS/ {print $2}' "/proc/$PID/status"; }
active() { curl -fsS "$HTTP/metrics" | awk '/^adawam_active_sessions / {print $2}'; }

"$BIN/adawam-load" run --quiet --target "$TARGET" --url "$URL" --pattern closed --control-hz 0 \
  --sessions "$SESSIONS" --mode "$MODE" --duration-secs 15 --out "$OUT/capacity" > /dev/null
CAPACITY=$(python -c "import json; print(json.load(open('$OUT/capacity/summary.json'))['throughput'])")
RATE=$(python -c "print(round($CAPACITY * $FRACTION, 1))")
echo "capacity ${CAPACITY} chunks/s; soaking at ${RATE}/s (${FRACTION}) for ${SECS}s over $TARGET"
echo "elapsed_s,requests,ok,errors,p50_ms,p99_ms,rss_kib,active_sessions" > "$OUT/soak.csv"
START=$(date +%s); W=0
while [ $(( $(date +%s) - START )) -lt "$SECS" ]; do
  kill -0 $PID 2>/dev/null || { echo "the server died; see $OUT/server.log" >&2; exit 1; }
  # Twice the sessions of the calibration, so Poisson bursts find an idle one.
  "$BIN/adawam-load" run --quiet --target "$TARGET" --url "$URL" --pattern open --rate "$RATE" \
    --sessions "$((SESSIONS * 2))" --mode "$MODE" --duration-secs "$WINDOW" --out "$OUT/window-$W" > /dev/null
  python - "$OUT/window-$W/summary.json" "$(( $(date +%s) - START ))" "$(rss)" "$(active)" >> "$OUT/soak.csv" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
errors = ";".join(f"{k}={v}" for k, v in sorted(s["errors"].items())) or "none"
l = s["latency_ms"]
print(f"{sys.argv[2]},{s['requests']},{s['ok']},{errors},{l['p50']:.2f},{l['p99']:.2f},{sys.argv[3]},{sys.argv[4]}")
PY
  tail -n 1 "$OUT/soak.csv"
  W=$((W + 1))
done
python - "$OUT/soak.csv" <<'PY'
import csv, sys
rows = list(csv.DictReader(open(sys.argv[1])))
req = sum(int(r["requests"]) for r in rows); ok = sum(int(r["ok"]) for r in rows)
first, last = int(rows[0]["rss_kib"]), int(rows[-1]["rss_kib"])
peak = max(int(r["rss_kib"]) for r in rows)
print(f"{len(rows)} windows: {req} requests, {ok} ok, {req - ok} failed; "
      f"RSS first {first / 1024:.1f} MiB, last {last / 1024:.1f} MiB, peak {peak / 1024:.1f} MiB "
      f"(drift {100 * (last - first) / first:+.1f}%); p99 per window "
      f"{min(float(r['p99_ms']) for r in rows):.1f}-{max(float(r['p99_ms']) for r in rows):.1f} ms")
sys.exit(0 if req == ok else 1)
PY
