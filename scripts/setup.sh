#!/usr/bin/env bash
# Create (or update) the project's virtual environment in .venv and install mapsam with its
# test extras, pinned in pyproject.toml. Safe to run again: pip skips what is already there.
set -euo pipefail
cd "$(dirname "$0")/.."
export SAM2_BUILD_CUDA=0
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip==25.3 >/dev/null 2>&1 || true
.venv/bin/python -m pip install --quiet -e ".[test]"
bash scripts/fetch_models.sh
