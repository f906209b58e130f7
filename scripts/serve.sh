#!/usr/bin/env bash
# Builds AdaWAM Serve (release) and serves the embedded default model:
# HTTP on 127.0.0.1:8080, gRPC on 127.0.0.1:50051. Arguments go to
# `adawam serve`; see `scripts/serve.sh --help` and docs/configuration.md.
# First run: installs libtorch (torch==2.13.0 into .venv/), Node.js and npm
# when missing (apt, for the inspector page's build) and compiles.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/system-deps.sh --build
# shellcheck source=scripts/env.sh
. scripts/env.sh
cargo build --release --quiet -p adawam-server
exec target/release/adawam serve "$@"
