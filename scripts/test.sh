#!/usr/bin/env bash
# Runs every check and test of the project: formatting, clippy with
# -D warnings, the unit tests beside the code, the end-to-end tests under
# tests/ against the real `adawam` binary, and the Python tests that drive it
# with real clients (the PyPI openpi-client, a real redis-server, a real
# Envoy), the validation of deploy/ (Kubernetes schemas, promtool, Envoy,
# hadolint), and schemathesis against the HTTP API's /openapi.json.
# First run: installs libtorch (torch==2.13.0 into .venv/), redis-server and
# promtool (apt, scripts/system-deps.sh), and compiles.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/system-deps.sh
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
echo "== deploy/ validation"
bash scripts/validate-deploy.sh
echo "== python tests (real openpi-client against the real server)"
python -m pytest -q tests/python
echo "== schemathesis against /openapi.json (no 5xx, every answer matches the schema)"
bash scripts/schemathesis.sh
