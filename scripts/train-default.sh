#!/usr/bin/env bash
# Makes the embedded default model, from its seed to models/default/:
# demonstrations of adawam-world, the annotation pipeline, stage 1, stage 2,
# six DAgger rounds and stage 2 again (training/tiny.toml), on the CPU.
# About 85 minutes on 2 cores (docs/training.md). The directory it writes is a model directory plus the run's log,
# loss curves and report; the server compiles its three model files in.
#
#   bash scripts/train-default.sh [OUT_DIR]     # default: models/default
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
# shellcheck source=scripts/env.sh
. scripts/env.sh
out="${1:-models/default}"
cargo build --release --quiet -p adawam-training
./target/release/adawam-train --config training/tiny.toml --out "$out"
