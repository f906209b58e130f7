#!/usr/bin/env bash
# Makes the embedded default model, from its seed to models/default/:
# demonstrations of adawam-world, the annotation pipeline, stage 1, stage 2,
# DAgger rounds 1-6 and stage 2 again; then a second run that resumes that
# backbone for DAgger rounds 7-10 (its aggregate starts empty) and stage 2
# again; then a third that trains the text reasoner alone, from its seed,
# on the final backbone (--reasoner-only: one stage 2, about a minute)
# (training/tiny.toml), on the CPU. About 120 minutes on 2 cores
# (docs/training.md). The directory it writes is a model directory plus the
# runs' logs, loss curves and reports (the first run's as rounds1-6-*, the
# second's as rounds7-10-*); the server compiles its three model files in.
#
#   bash scripts/train-default.sh [OUT_DIR]     # default: models/default
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
# shellcheck source=scripts/env.sh
. scripts/env.sh
out="${1:-models/default}"
first="$(mktemp -d)"
second="$(mktemp -d)"
trap 'rm -rf "$first" "$second"' EXIT
cargo build --release --quiet -p adawam-training
./target/release/adawam-train --config training/tiny.toml --dagger-rounds 1-6 --out "$first"
./target/release/adawam-train --config training/tiny.toml --dagger-rounds 7-10 --resume-stage1 "$first" --out "$second"
./target/release/adawam-train --config training/tiny.toml --reasoner-only --resume-stage1 "$second" --out "$out"
# Only the first run has a stage 1: its curves are the first run's loss.png.
cp "$first/loss.png" "$out/loss.png"
for f in training-log.txt training.json loss.csv loss-stage2.png loss-dagger.png; do
  cp "$first/$f" "$out/rounds1-6-$f"
  cp "$second/$f" "$out/rounds7-10-$f"
done
rm -f "$out/loss-dagger.png"
