#!/usr/bin/env bash
# Runs the cargo-fuzz targets of fuzz/ (every decoder of untrusted input).
#
#   scripts/fuzz.sh                    # every target, 600 s each, one after another
#   scripts/fuzz.sh image_decode       # one target
#   FUZZ_SECONDS=60 FUZZ_JOBS=2 scripts/fuzz.sh   # shorter, two targets at once
#
# Installs cargo-fuzz into .cache/tools (once). cargo-fuzz passes `-Z` flags
# to rustc, which a stable toolchain accepts with RUSTC_BOOTSTRAP=1; no
# nightly toolchain is needed. Targets are built with debug assertions (so
# integer overflow panics) and without a sanitizer: the decoders are safe
# Rust, and what they can do wrong is panic, abort, hang or exhaust memory,
# which libFuzzer catches as it is (-rss_limit_mb, -timeout).
#
# New inputs go to target/fuzz-corpus/TARGET (not committed); the committed
# seeds are fuzz/corpus/TARGET. A crash is written to fuzz/artifacts/TARGET/
# and the script exits non-zero. Logs: target/fuzz-logs/TARGET.log.
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=scripts/env.sh
source scripts/env.sh >/dev/null
TOOLS="$PWD/.cache/tools"
if [ ! -x "$TOOLS/bin/cargo-fuzz" ]; then
  cargo install --root "$TOOLS" cargo-fuzz --version 0.13.2 --locked
fi
export PATH="$TOOLS/bin:$PATH"
export RUSTC_BOOTSTRAP=1
SECONDS_EACH="${FUZZ_SECONDS:-600}"
JOBS="${FUZZ_JOBS:-1}"
FLAGS=(--sanitizer none --debug-assertions --fuzz-dir fuzz)
if [ "$#" -gt 0 ]; then TARGETS=("$@"); else mapfile -t TARGETS < <(cargo fuzz list --fuzz-dir fuzz); fi
if [ "${#TARGETS[@]}" -eq 1 ]; then cargo fuzz build "${FLAGS[@]}" "${TARGETS[0]}"; else cargo fuzz build "${FLAGS[@]}"; fi
mkdir -p target/fuzz-logs
run_one() {
  local t="$1"
  mkdir -p "target/fuzz-corpus/$t" "fuzz/corpus/$t"
  echo "fuzzing $t for ${SECONDS_EACH}s (log: target/fuzz-logs/$t.log)"
  if cargo fuzz run "${FLAGS[@]}" "$t" "target/fuzz-corpus/$t" "fuzz/corpus/$t" -- \
      -max_total_time="$SECONDS_EACH" -rss_limit_mb=2048 -timeout=10 -max_len=262144 \
      -print_final_stats=1 > "target/fuzz-logs/$t.log" 2>&1; then
    echo "$t: no crash; $(grep -E 'stat::number_of_executed_units' "target/fuzz-logs/$t.log" | awk '{print $2}') runs, $(grep -E 'stat::peak_rss_mb' "target/fuzz-logs/$t.log" | awk '{print $2}') MB peak"
  else
    echo "$t: FAILED (see target/fuzz-logs/$t.log and fuzz/artifacts/$t/)"; return 1
  fi
}
status=0
if [ "$JOBS" -gt 1 ]; then
  pids=()
  for t in "${TARGETS[@]}"; do
    run_one "$t" & pids+=("$!")
    while [ "$(jobs -rp | wc -l)" -ge "$JOBS" ]; do sleep 1; done
  done
  for p in "${pids[@]}"; do wait "$p" || status=1; done
else
  for t in "${TARGETS[@]}"; do run_one "$t" || status=1; done
fi
exit "$status"
