#!/usr/bin/env bash
# Create (or update) the project's virtual environment in .venv and install mapsam with its
# test extras: direct dependencies pinned in pyproject.toml, every transitive one constrained
# by requirements.lock (regenerate it with `.venv/bin/pip freeze --exclude-editable` after a
# deliberate upgrade). Safe to run again: pip skips what is already there.
# `--bench` also installs the benchmark extra (Open3D).
set -euo pipefail
cd "$(dirname "$0")/.."
export SAM2_BUILD_CUDA=0
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip==25.3 >/dev/null 2>&1 || true
.venv/bin/python -m pip install --quiet -c requirements.lock -e ".[test]"
if [ "${1:-}" = "--bench" ]; then
    # Open3D, only to benchmark the map against it; its wheel needs Debian's libusb.
    dpkg -s libusb-1.0-0 >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq libusb-1.0-0; }
    .venv/bin/python -m pip install --quiet -c requirements.lock -e ".[test,bench]"
fi
bash scripts/fetch_models.sh
