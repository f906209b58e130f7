#!/usr/bin/env bash
# schemathesis against the HTTP API's own /openapi.json, on a real server
# with API keys: every operation, property-based and stateful (create a
# session, then act/get/reset/delete it through the schema's links).
#
#   scripts/schemathesis.sh            # run by scripts/test.sh
#   ST_EXAMPLES=200 scripts/schemathesis.sh   # longer
#
# Passes only when no answer is a 5xx and every answer matches the schema:
# its status code, content type, headers and body. Runs twice: with a valid
# key (the operations' real logic) and with none (every /v1 operation must
# answer its documented 401). Fixed seed; a report goes to target/schemathesis/.
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=scripts/env.sh
source scripts/env.sh >/dev/null
BIN="${CARGO_TARGET_DIR:-target}/debug/adawam"
[ -x "$BIN" ] || { echo "$BIN is missing: cargo build -p adawam-server" >&2; exit 1; }
OUT=target/schemathesis
mkdir -p "$OUT"
KEY="schemathesis-key-0123456789abcdef"
ADAWAM_API_KEYS="schemathesis:$KEY" RUST_LOG=warn "$BIN" serve --host 127.0.0.1 \
  --http-port 0 --grpc-port 0 --openpi-port 0 > "$OUT/server.stdout" 2> "$OUT/server.log" &
PID=$!
trap 'kill $PID 2>/dev/null; wait $PID 2>/dev/null || true' EXIT
for _ in $(seq 300); do
  grep -q "listening" "$OUT/server.stdout" 2>/dev/null && break
  kill -0 $PID 2>/dev/null || { cat "$OUT/server.log" >&2; exit 1; }
  sleep 0.1
done
HTTP="http://$(sed -n 's/.*http=\([^ ]*\).*/\1/p' "$OUT/server.stdout")"
CHECKS=not_a_server_error,status_code_conformance,content_type_conformance,response_headers_conformance,response_schema_conformance
EXAMPLES="${ST_EXAMPLES:-100}"
echo "schemathesis: $HTTP/openapi.json with a key ($EXAMPLES examples per operation)"
schemathesis run "$HTTP/openapi.json" --checks "$CHECKS" -n "$EXAMPLES" \
  --generation-deterministic -H "Authorization: Bearer $KEY" \
  --report junit --report-junit-path "$OUT/with-key.xml" > "$OUT/with-key.txt" 2>&1 \
  || { cat "$OUT/with-key.txt"; exit 1; }
tail -n 12 "$OUT/with-key.txt"
echo "schemathesis: $HTTP/openapi.json without a key"
schemathesis run "$HTTP/openapi.json" --checks "$CHECKS" -n 10 \
  --generation-deterministic --report junit --report-junit-path "$OUT/without-key.xml" \
  > "$OUT/without-key.txt" 2>&1 || { cat "$OUT/without-key.txt"; exit 1; }
tail -n 12 "$OUT/without-key.txt"
# The server survived it all, and never logged the key.
curl -fsS "$HTTP/healthz" > /dev/null
if grep -q "$KEY" "$OUT/server.log"; then echo "the API key reached the log" >&2; exit 1; fi
echo "schemathesis: passed"
