#!/usr/bin/env bash
# The held-out synthetic set at the users' resolution (issue 9, docs/MODEL.md): N scenes of every kind,
# seeds 2000000 + k (training uses seeds < 1000000, validation 1000000..), 7 views, SIZE (default 320x256).
#   bash scripts/make_eval_set_users.sh                         -> data_cache/eval_320x256, 5 scenes per kind
#   bash scripts/make_eval_set_users.sh data_cache/eval_640x512 1 640x512   (the smaller 640x512 subset)
#   bash scripts/make_eval_set_users.sh data_cache/tune_320x256 3 320x256 2300000
#       (the tuning set of the depth completion's settings, seeds 2300000 + k: kept apart from the yardstick)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-data_cache/eval_320x256}
N=${2:-5}
SIZE=${3:-320x256}
BASE=${4:-2000000}
for kind in object indoor outdoor; do
    for k in $(seq 0 $((N - 1))); do
        seed=$((BASE + k))
        dir="$OUT/${kind}_${seed}"
        [ -d "$dir" ] || .venv/bin/nr2 synth "$dir" --seed "$seed" --kind "$kind" --views 7 --size "$SIZE" >/dev/null
    done
done
echo "$OUT"
