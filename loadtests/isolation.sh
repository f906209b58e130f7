#!/usr/bin/env bash
# Isolation against the yield share: for each --video-yield-share given,
# its own release server, the saturation and always-visual runs that price
# a dream, then TRIALS pairs of Poisson loads at about 60% executor
# utilisation (all action-only, and 25% of sessions dreaming at the rate
# that costs the same), 15 s each; prints the p99 ratio per trial.
#
#   bash loadtests/isolation.sh 4 16       # about 2.5 minutes per share
#
# Results under target/perf/iso-<time>/. The figures.sh isolation row is
# one such trial at the server's default share.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
. scripts/env.sh >/dev/null 2>&1
cargo build --release -q -p adawam-server --bin adawam -p adawam-loadtests --bin adawam-load
TRIALS="${TRIALS:-2}"
LOAD=target/release/adawam-load
OUT=target/perf/iso-$(date -u +%H%M%S)
mkdir -p "$OUT"
# shellcheck source=loadtests/server.sh
. loadtests/server.sh
load() { local l="$1"; shift; "$LOAD" run --quiet --label "$l" --metrics-url "$HTTP" --duration-secs 15 --max-requests 100000 --out "$OUT/$l" "$@" > /dev/null 2>&1; }
for share in "$@"; do
  start_server --torch-threads 1 --video-yield-share "$share"
  load sat_$share --target grpc --url "$GRPC" --sessions 32 --mode action_only
  load vr1_$share --target grpc --url "$GRPC" --sessions 32 --mode forced:tr=0,vr=1
  read -r RATE MIXED < <(python3 -c "
import json
t=lambda l: json.load(open('$OUT/'+l+'/summary.json'))['throughput']
r=0.6*t('sat_$share'); c=t('sat_$share')/t('vr1_$share'); print(round(r,1), round(r/(0.75+0.25*c),1))")
  for i in $(seq 1 "$TRIALS"); do
    load a_${share}_$i --target grpc --url "$GRPC" --pattern open --rate "$RATE" --sessions 64 --mode action_only
    load m_${share}_$i --target grpc --url "$GRPC" --pattern open --rate "$MIXED" --sessions 64 --mode action_only@48 --mode forced:tr=0,vr=1@16
    python3 -c "
import json
a=json.load(open('$OUT/a_${share}_$i/summary.json')); m=json.load(open('$OUT/m_${share}_$i/summary.json'))
pa=a['latency_ms']['p99']; pm=m['latency_by_mode_ms']['action_only']['p99']
print('share $share trial $i: rates', a['offered_rate'], m['offered_rate'], 'p99', round(pm,1), '/', round(pa,1), '=', round(pm/pa,2), 'dream p50', round(m['latency_by_mode_ms'].get('forced:tr=0,vr=1',{}).get('p50',0),1))"
  done
  stop_server
done
