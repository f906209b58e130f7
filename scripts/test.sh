#!/usr/bin/env bash
# Runs every check and test of the project: formatting, clippy with
# -D warnings, the unit tests beside the code, and the end-to-end tests under
# tests/ against the real `adawam` binary.
# First run: installs libtorch (torch==2.13.0 into .venv/) and compiles.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
# shellcheck source=scripts/env.sh
. scripts/env.sh
echo "== rustfmt"
cargo fmt --all -- --check
echo "== clippy"
cargo clippy --workspace --all-targets --quiet -- -D warnings
echo "== build (the end-to-end tests run the real binary)"
cargo build --workspace --bins --quiet
echo "== tests"
cargo test --workspace "$@"
