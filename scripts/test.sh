#!/usr/bin/env bash
# Set up from scratch and run the tests (the README's test command; .ci/run calls it).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/ruff check .
.venv/bin/python -m pytest -m "not slow and not browser" -q "$@"
