#!/usr/bin/env bash
# Set up from scratch and run the tests (the README's test command; .ci/run calls it).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/ruff check .
# The default suite: no slow, stack, chaos or browser tests (.ci/run runs those); see README "The tests".
.venv/bin/python -m pytest -m "not slow and not stack and not chaos and not browser" -q "$@"
