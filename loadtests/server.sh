# Sourced by the load scripts: one release `adawam serve` on free 127.0.0.1
# ports, its logs under $OUT.
#
#   start_server [serve flags...]   # sets SERVER_PID, HTTP, GRPC, OPENPI
#   stop_server
#
# The script that sources it sets OUT and has built target/release/adawam;
# stop_server runs on exit.
SERVER_PID=""
start_server() {
  local log="$OUT/server.stdout"
  target/release/adawam serve --host 127.0.0.1 --http-port 0 --grpc-port 0 --openpi-port 0 \
    "$@" > "$log" 2> "$OUT/server.stderr" &
  SERVER_PID=$!
  for _ in $(seq 1 600); do
    if grep -q "listening" "$log" 2>/dev/null; then break; fi
    sleep 0.1
  done
  local line; line="$(grep listening "$log")"
  HTTP="http://$(sed -E 's/.*http=([^ ]+).*/\1/' <<<"$line")"
  GRPC="http://$(sed -E 's/.*grpc=([^ ]+).*/\1/' <<<"$line")"
  OPENPI="ws://$(sed -E 's/.*openpi=([^ ]+).*/\1/' <<<"$line")"
}
stop_server() {
  if [ -n "$SERVER_PID" ]; then
    kill "$SERVER_PID" 2>/dev/null || true
    wait "$SERVER_PID" 2>/dev/null || true
    SERVER_PID=""
  fi
}
trap stop_server EXIT
