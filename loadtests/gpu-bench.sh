#!/usr/bin/env bash
# The same measurements on a GPU machine (CUDA libtorch from the torch wheel):
#
#   bash loadtests/gpu-bench.sh              # cuda:0, bf16
#   DEVICE=cuda:1 DTYPE=f32 bash loadtests/gpu-bench.sh
#
# First Fast-WAM at the released LIBERO architecture (5B video + 1B action
# expert, random weights): per-module ms, chunks/s at B = 1, 8, 16, 32 and
# <VR> fractions 0, 0.1, 1, each module against the roofline (PEAK_TFLOPS,
# BANDWIDTH_GBS: an H100 SXM's dense bf16 and HBM figures by default), and
# the cached action steps against the reference's way. Then Qwen3-VL-4B
# (the text reasoner): decode throughput at B = 1, 8, 32. Then the whole
# AdaWAM configuration built on the device and its memory plan. Then the tiny
# model's in-process batched step at B = 1, 8, 32 and <VR> fractions 0,
# 0.25, 1.0, and a server on the GPU under saturating gRPC loads. Results go to
# target/perf-gpu/<time>/ as JSON (and the load runs' PNGs); the last lines
# print them. Compare with `python3 loadtests/cost_model.py`, which predicts
# the real-scale model, not this tiny one.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
# shellcheck source=scripts/env.sh
. scripts/env.sh
DEVICE="${DEVICE:-cuda}"
DTYPE="${DTYPE:-bf16}"
DURATION="${DURATION:-10}"
OUT="${OUT:-target/perf-gpu/$(date -u +%Y%m%dT%H%M%SZ)}"
mkdir -p "$OUT"
python -c 'import torch; assert torch.cuda.is_available(), "torch sees no CUDA device"; print(torch.cuda.get_device_name(0))' | tee "$OUT/device.txt"
cargo build --release -q -p adawam-server --bin adawam -p adawam-loadtests --bin adawam-load
LOAD=target/release/adawam-load
"$LOAD" fastwam --config libero --device "$DEVICE" --dtype "$DTYPE" --batch 1,8,16,32 \
  --vr-fraction 0,0.1,1 --iters 5 --compare-reference \
  --peak-tflops "${PEAK_TFLOPS:-989}" --bandwidth-gbs "${BANDWIDTH_GBS:-3350}" > "$OUT/fastwam_libero.json"
# The text reasoner (Qwen3-VL-4B's shapes, random weights): vision over two
# 256x256 views per row, the 190-token prompt prefill, and the decode step
# at B = 1, 8, 32 against its weight-bandwidth floor.
"$LOAD" qwen3vl --device "$DEVICE" --dtype "$DTYPE" --batch 1,8,32 --prompt 190 --tokens 24 --iters 3 \
  --peak-tflops "${PEAK_TFLOPS:-989}" --bandwidth-gbs "${BANDWIDTH_GBS:-3350}" > "$OUT/qwen3vl_4b.json"
# The whole AdaWAM configuration (Fast-WAM's experts, the router, the Wan2.2
# VAE, umT5-XXL, Qwen3-VL-4B) built on the device at once with random
# weights, and the device memory plan `adawam serve` derives from it; the
# device's memory in use is sampled meanwhile (nvidia-smi, every 200 ms).
nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -lms 200 > "$OUT/plan_gpu_memory_mib.txt" &
SMI=$!
"$LOAD" plan --device "$DEVICE" --dtype "$DTYPE" --device-memory-gb "${DEVICE_MEMORY_GB:-80}" > "$OUT/plan_adawam.json"
kill "$SMI" 2>/dev/null || true
echo "peak device memory while building: $(sort -n "$OUT/plan_gpu_memory_mib.txt" | tail -1) MiB" | tee "$OUT/plan_gpu_peak.txt"
for b in 1 8 32; do
  for f in 0 0.25 1.0; do
    "$LOAD" in-process --device "$DEVICE" --dtype "$DTYPE" --batch "$b" --vr-fraction "$f" \
      --seconds "$DURATION" --out "$OUT/inproc_b${b}_vr$f.json"
  done
done
# shellcheck source=loadtests/server.sh
. loadtests/server.sh
start_server --device "$DEVICE" --dtype "$DTYPE"
for n in 1 32; do
  "$LOAD" run --quiet --target grpc --url "$GRPC" --metrics-url "$HTTP" --sessions "$n" \
    --mode action_only --duration-secs "$DURATION" --label "sat_$n" --out "$OUT/sat_$n"
done
"$LOAD" run --quiet --target grpc --url "$GRPC" --metrics-url "$HTTP" --sessions 32 \
  --mix request --mode action_only@3 --mode forced:tr=0,vr=1@1 --duration-secs "$DURATION" --label vr_0.25 --out "$OUT/vr_0.25"
for f in "$OUT"/fastwam_libero.json "$OUT"/qwen3vl_4b.json "$OUT"/plan_adawam.json "$OUT"/inproc_*.json "$OUT"/*/summary.json; do echo "$f: $(tr -d '\n ' < "$f" | cut -c1-300)"; done
