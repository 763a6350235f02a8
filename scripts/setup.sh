#!/usr/bin/env bash
# Set up a fresh machine: system libraries, a virtual environment and the project.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then
    if [ "$(id -u)" = 0 ]; then
        apt-get install -y libusb-1.0-0 >/dev/null 2>&1 || (apt-get update >/dev/null && apt-get install -y libusb-1.0-0 >/dev/null)
    else
        sudo apt-get install -y libusb-1.0-0
    fi
fi
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/pip install -q --upgrade pip
# Pinned torch first: the CPU build; any other request pulls a multi-GB CUDA build.
.venv/bin/pip install -q torch==2.13.0
.venv/bin/pip install -q -e '.[dev,sfm]'
# The depth sweep's fused CPU kernels (C++, about a minute once per machine; without a compiler the engine
# uses the PyTorch ops, a little slower): compiled now so that no first job or test waits for them.
.venv/bin/python -m mvs.model.cpu_kernels \
    || echo "setup: NOTE: the fused CPU kernels were not built (g++ and ninja needed): the engine uses the PyTorch ops" >&2

# The web dashboard: front-end packages from the npm registry (service/web/package-lock.json) and a Vite
# build into service/dashboard/, which the API serves at /. Without Node.js the API still runs; / says
# the dashboard is not built.
if command -v npm >/dev/null 2>&1; then
    if [ ! -f service/web/node_modules/.package-lock.json ] \
        || [ service/web/package-lock.json -nt service/web/node_modules/.package-lock.json ]; then
        (cd service/web && npm ci --no-audit --no-fund --loglevel=error) \
            || echo "setup: WARNING: npm ci failed in service/web: the web dashboard is not built" >&2
    fi
    (cd service/web && npm run --silent build >/dev/null) \
        || echo "setup: WARNING: the dashboard build failed (cd service/web && npm run build)" >&2
else
    echo "setup: WARNING: npm not found: the web dashboard is not built (install Node.js >= 20.19 and npm)" >&2
fi
# Debian's Chromium and its driver for the browser tests (tests/browser, marker "browser").
if ! command -v chromium >/dev/null 2>&1 || ! command -v chromedriver >/dev/null 2>&1; then
    if [ "$(id -u)" = 0 ]; then
        SUDO=
    else
        SUDO=sudo
    fi
    { DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y chromium chromium-driver >/dev/null 2>&1 \
        || { $SUDO apt-get update >/dev/null && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y chromium chromium-driver >/dev/null; }; } \
        || echo "setup: WARNING: could not install chromium and chromium-driver: the browser tests will be skipped" >&2
fi
