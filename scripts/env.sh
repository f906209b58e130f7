# shellcheck shell=bash
# Source this file: it installs libtorch (once) and exports what tch needs.
#
#   . scripts/env.sh
#
# What it does, idempotently and inside the project only:
#   * creates .venv/ with Python 3.11 if it is missing;
#   * installs torch==2.13.0 (the libtorch that tch 0.26 is built against),
#     the Python packages the tests use (scripts/requirements.txt) and the
#     project's Python client (client-sdk/python, editable), but only when
#     .venv/.adawam-deps records a different hash of those files;
#   * exports LIBTORCH_USE_PYTORCH=1 so tch's build script finds that torch,
#     and puts torch's lib/ folder on LD_LIBRARY_PATH for run time.
# A second run does nothing but the exports (well under a second).

ADAWAM_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export ADAWAM_ROOT
ADAWAM_VENV="${ADAWAM_VENV:-$ADAWAM_ROOT/.venv}"
ADAWAM_PYTHON="${ADAWAM_PYTHON:-python3.11}"
command -v "$ADAWAM_PYTHON" >/dev/null 2>&1 || ADAWAM_PYTHON=python3

adawam_setup_python() {
  local req="$ADAWAM_ROOT/scripts/requirements.txt"
  local stamp="$ADAWAM_VENV/.adawam-deps"
  local want
  local sdk="$ADAWAM_ROOT/client-sdk/python"
  want="$(cat "$req" "$sdk/pyproject.toml" | sha256sum | cut -d' ' -f1)"
  if [ ! -x "$ADAWAM_VENV/bin/python" ]; then
    echo "adawam: creating $ADAWAM_VENV" >&2
    "$ADAWAM_PYTHON" -m venv "$ADAWAM_VENV" || return 1
  fi
  if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    echo "adawam: installing Python requirements (torch 2.13.0 is ~4.7 GB, once)" >&2
    "$ADAWAM_VENV/bin/python" -m pip install --quiet --disable-pip-version-check \
      -r "$req" -e "$sdk" || return 1
    "$ADAWAM_VENV/bin/python" -c 'import os, torch; print(os.path.join(os.path.dirname(torch.__file__), "lib"))' \
      > "$ADAWAM_VENV/.adawam-torch-lib" || return 1
    echo "$want" > "$stamp"
  fi
}

adawam_setup_python || { echo "adawam: Python set-up failed" >&2; return 1 2>/dev/null || exit 1; }

export VIRTUAL_ENV="$ADAWAM_VENV"
export PATH="$ADAWAM_VENV/bin:$PATH"
export LIBTORCH_USE_PYTORCH=1
# torch-sys refuses a libtorch whose version it does not expect; we pin the
# matching one above, so the check stays on.
ADAWAM_TORCH_LIB="$(cat "$ADAWAM_VENV/.adawam-torch-lib")"
export ADAWAM_TORCH_LIB
case ":${LD_LIBRARY_PATH:-}:" in
  *":$ADAWAM_TORCH_LIB:"*) ;;
  *) export LD_LIBRARY_PATH="$ADAWAM_TORCH_LIB${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}" ;;
esac
