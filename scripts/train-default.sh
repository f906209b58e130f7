#!/usr/bin/env bash
# Makes the embedded default model, from its seed to models/default/
# (training/tiny.toml, on the CPU, 107 minutes on the 2-core VM with
# nothing else running, session 31; docs/training.md):
#   1. demonstrations of adawam-world, the annotation pipeline, stage 1,
#      stage 2, DAgger rounds 1-6 and stage 2 again;
#   2. a run that resumes that backbone for DAgger rounds 7-8 (its
#      aggregate starts empty) and stage 2 again;
#   3. --reasoner-only: the text reasoner trained alone, from its seed, on
#      the final backbone (one stage 2, about a minute);
#   4. --refit-visual: only the router's <VR> logit fitted again to the
#      [refit_visual] labels (about three minutes);
#   5. --action-prefix: only the ActionDiT trained for real-time chunking
#      on asynchronous rollouts, reading the prefix's summary
#      ([action_prefix], about 42 minutes);
#   6. --action-prefix-polish: four more such rounds, half of them
#      synchronous ([action_prefix.polish], about 11 minutes).
# The directory it writes is a model directory plus the runs' logs, loss
# curves and reports (runs 1-5 as rounds1-6-*, rounds7-8-*, reasoner-*,
# refit-*, action-prefix-*); the server compiles its three model files in.
#
#   bash scripts/train-default.sh [OUT_DIR]     # default: models/default
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
# shellcheck source=scripts/env.sh
. scripts/env.sh
out="${1:-models/default}"
first="$(mktemp -d)"
second="$(mktemp -d)"
third="$(mktemp -d)"
fourth="$(mktemp -d)"
fifth="$(mktemp -d)"
trap 'rm -rf "$first" "$second" "$third" "$fourth" "$fifth"' EXIT
cargo build --release --quiet -p adawam-training
train() { ./target/release/adawam-train --config training/tiny.toml "$@"; }
train --dagger-rounds 1-6 --out "$first"
train --dagger-rounds 7-8 --resume-stage1 "$first" --out "$second"
train --reasoner-only --resume-stage1 "$second" --out "$third"
train --refit-visual --resume-stage1 "$third" --out "$fourth"
train --action-prefix --resume-stage1 "$fourth" --out "$fifth"
train --action-prefix-polish --resume-stage1 "$fifth" --out "$out"
# Only the first run has a stage 1: its curves are the first run's loss.png.
cp "$first/loss.png" "$out/loss.png"
for f in training-log.txt training.json loss.csv loss-stage2.png loss-dagger.png; do
  cp "$first/$f" "$out/rounds1-6-$f"
  cp "$second/$f" "$out/rounds7-8-$f"
done
for f in training-log.txt training.json loss.csv loss-stage2.png; do
  cp "$third/$f" "$out/reasoner-$f"
done
for f in training-log.txt training.json loss.csv; do
  cp "$fourth/$f" "$out/refit-$f"
done
for f in training-log.txt training.json loss.csv loss-action-prefix.png; do
  cp "$fifth/$f" "$out/action-prefix-$f"
done
rm -f "$out/loss-stage2.png" "$out/loss-dagger.png"
