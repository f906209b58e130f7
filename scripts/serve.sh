#!/usr/bin/env bash
# Builds AdaWAM Serve (release) and runs the main program on the embedded
# default model. Arguments go to `adawam run`; see `scripts/serve.sh --help`.
# First run: installs libtorch (torch==2.13.0 into .venv/) and compiles.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
# shellcheck source=scripts/env.sh
. scripts/env.sh
cargo build --release --quiet -p adawam-server
exec target/release/adawam run "$@"
