#!/usr/bin/env bash
# The main job end to end on this machine, with the embedded defaults (the README's first command):
#   1. generate a synthetic scene with exact ground truth         (nr2 synth)
#   2. start the service: SQLite, a local object folder, jobs run in the API process, localhost only
#   3. submit the scene with the client, wait, download the results (nr2 submit --wait --out)
#   4. stop the service, print the metrics summary, the path of the point cloud and the job's
#      dashboard URL (with --keep the service keeps running for a person to open that URL)
#
# Usage: bash scripts/demo.sh [--keep] [FOLDER]  (default out/demo; run scripts/setup.sh first)
# Knobs: DEMO_VIEWS (5), DEMO_SIZE (320x256), DEMO_NUM_DEPTH (128), DEMO_SEED (1), DEMO_KIND (object),
#        DEMO_FUSION (for objects "calibrated": no smoothing and the fixed fusion, the setting calibrated on
#        held-out object scenes at 320x256, docs/MODEL.md; otherwise "paper": the service's defaults, the
#        edge-aware smoothing and NR2-Net's dynamic fusion).
# FOLDER keeps scene/, service/ (database, objects, serve.log) and results/; a rerun replaces them.
set -euo pipefail
cd "$(dirname "$0")/.."

NR2=.venv/bin/nr2
PY=.venv/bin/python
if [ ! -x "$NR2" ]; then
    echo "demo: $NR2 not found: run 'bash scripts/setup.sh' first" >&2
    exit 2
fi

KEEP=0
FOLDER=
for arg in "$@"; do
    case "$arg" in
        --keep) KEEP=1 ;;
        -*) echo "demo: unknown option $arg (usage: bash scripts/demo.sh [--keep] [FOLDER])" >&2; exit 2 ;;
        *) FOLDER=$arg ;;
    esac
done
OUT=${FOLDER:-out/demo}
VIEWS=${DEMO_VIEWS:-5}
SIZE=${DEMO_SIZE:-320x256}
NUM_DEPTH=${DEMO_NUM_DEPTH:-128}
SEED=${DEMO_SEED:-1}
KIND=${DEMO_KIND:-object}
FUSION=${DEMO_FUSION:-$([ "$KIND" = object ] && echo calibrated || echo paper)}
case "$FUSION" in
    # The setting chosen by scripts/fusion_grid.py on four held-out object scenes of 5 views at 320x256, D = 128,
    # among the smoothing none/wls and 203 fusion settings (docs/eval/fusion_calibration_object_320_raw_fine.json,
    # docs/MODEL.md): it is calibrated for objects at that size, not for indoor or outdoor scenes.
    calibrated) FUSION_PARAMS=(--param smoothing=none --param fusion=fixed --param fixed_rel_depth=0.004
                               --param fixed_reproj_px=2 --param fixed_min_views=1 --param fixed_prob=0.4) ;;
    paper) FUSION_PARAMS=() ;;
    *) echo "demo: DEMO_FUSION must be 'calibrated' or 'paper', got '$FUSION'" >&2; exit 2 ;;
esac

mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
rm -rf "$OUT/scene" "$OUT/service" "$OUT/results" "$OUT/summary.txt"
mkdir -p "$OUT/service"
start=$(date +%s)

"$NR2" synth "$OUT/scene" --seed "$SEED" --kind "$KIND" --views "$VIEWS" --size "$SIZE"

PORT=$("$PY" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
SERVER=http://127.0.0.1:$PORT

# The embedded defaults under $OUT/service, whatever NR2_* this shell exports for another setup.
env -u NR2_DATABASE_URL -u NR2_STORAGE_URL -u NR2_WORK_DIR -u NR2_HOST -u NR2_PORT \
    NR2_DATA_DIR="$OUT/service" NR2_QUEUE=inprocess NR2_LOG_JSON=false \
    "$NR2" serve --host 127.0.0.1 --port "$PORT" >"$OUT/service/serve.log" 2>&1 &
SERVER_PID=$!

stop_server() {
    if kill -0 "$SERVER_PID" 2>/dev/null; then
        echo "demo: stopping the service (pid $SERVER_PID)" >&2
        kill -TERM "$SERVER_PID" 2>/dev/null || true
        wait "$SERVER_PID" 2>/dev/null || true
    fi
}
trap stop_server EXIT
trap 'exit 130' INT TERM

echo "demo: service starting on $SERVER (log: $OUT/service/serve.log)" >&2
for _ in $(seq 1 240); do
    if ! kill -0 "$SERVER_PID" 2>/dev/null; then
        echo "demo: the service exited while starting; its log:" >&2
        tail -n 20 "$OUT/service/serve.log" >&2
        exit 1
    fi
    if "$PY" -c 'import sys, urllib.request; urllib.request.urlopen(sys.argv[1] + "/readyz", timeout=2)' \
        "$SERVER" 2>/dev/null; then
        break
    fi
    sleep 0.5
done
if ! "$PY" -c 'import sys, urllib.request; urllib.request.urlopen(sys.argv[1] + "/readyz", timeout=2)' \
    "$SERVER" 2>/dev/null; then
    echo "demo: the service did not become ready in 120 s; its log:" >&2
    tail -n 20 "$OUT/service/serve.log" >&2
    exit 1
fi

# Data lines (job, metrics summary, point cloud) go to summary.txt and are shown once the service has
# stopped; progress and the job's log go to the terminal as they happen.
env -u NR2_API_KEY "$NR2" submit "$OUT/scene" --server "$SERVER" --param num_depth="$NUM_DEPTH" \
    ${FUSION_PARAMS[@]+"${FUSION_PARAMS[@]}"} --wait --out "$OUT/results" --what pointcloud,metrics,previews,depth >"$OUT/summary.txt"

JOB=$(sed -n 's/^job \([0-9a-f]\{8,\}\) .*/\1/p' "$OUT/summary.txt" | head -n 1)
DASHBOARD="$SERVER/#/jobs/$JOB"
if [ "$KEEP" = 0 ]; then
    stop_server
    trap - EXIT
fi
echo
grep -v '^point cloud: ' "$OUT/summary.txt"
echo "scene (with ground truth): $OUT/scene"
echo "depth maps and their previews: $OUT/results/depths, $OUT/results/previews"
echo "demo finished in $(( $(date +%s) - start )) s: $VIEWS views of $SIZE, $NUM_DEPTH depth planes, $FUSION fusion"
grep '^point cloud: ' "$OUT/summary.txt"
if [ "$KEEP" = 1 ]; then
    echo "dashboard: $DASHBOARD"
    echo "demo: the service keeps running (pid $SERVER_PID, log $OUT/service/serve.log); Ctrl-C stops it" >&2
    trap 'exit 130' INT TERM
    wait "$SERVER_PID" || true
else
    echo "dashboard (the service has stopped; rerun with --keep to open it): $DASHBOARD"
fi
