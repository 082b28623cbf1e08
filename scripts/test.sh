#!/usr/bin/env bash
# Set up the environment (scripts/setup.sh) and run the lint and the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# The report's 3D view is drawn by headless Chromium in one test: Debian's package, installed
# here where the machine allows it (root with apt-get; Debian's security updates move its
# version, so it is not pinned); elsewhere that test says why it is skipped.
if ! command -v chromium >/dev/null && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    { apt-get update -qq && apt-get install -y -qq chromium; } >/dev/null 2>&1 \
        || echo "test.sh: could not install chromium; the headless-browser test is skipped" >&2
fi
.venv/bin/ruff check src tests
.venv/bin/python -m pytest -q "$@"
