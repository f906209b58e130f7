#!/usr/bin/env bash
# Closed-loop evaluation of a model, as docs/evaluation.md reports it:
# builds the release `adawam` and `adawam-eval`, serves the model on
# 127.0.0.1 (free ports), runs adawam-eval against it over HTTP, stops the
# server. Extra arguments go to adawam-eval (e.g. --episodes 5).
#
#   bash scripts/evaluate.sh [MODEL_DIR] [OUT_DIR] [adawam-eval args...]
#   (defaults: the embedded default model, target/eval)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
# shellcheck source=scripts/env.sh
. scripts/env.sh
model="${1:-}"
out="${2:-target/eval}"
shift $(( $# > 2 ? 2 : $# ))
cargo build --release --quiet -p adawam-server -p adawam-eval
port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
http=$(port); grpc=$(port); openpi=$(port)
log="$(mktemp)"
args=(serve --host 127.0.0.1 --http-port "$http" --grpc-port "$grpc" --openpi-port "$openpi")
[ -n "$model" ] && args+=(--model-dir "$model")
./target/release/adawam "${args[@]}" >"$log" 2>&1 &
pid=$!
trap 'kill "$pid" 2>/dev/null || true; wait "$pid" 2>/dev/null || true' EXIT
for _ in $(seq 1 200); do
  grep -q "listening" "$log" 2>/dev/null && break
  kill -0 "$pid" 2>/dev/null || { cat "$log" >&2; exit 1; }
  sleep 0.1
done
./target/release/adawam-eval --url "http://127.0.0.1:$http" --out "$out" "$@"
