#!/usr/bin/env bash
# The held-out synthetic evaluation set of docs/MODEL.md: 20 scenes of every kind, seeds 2000000 + k
# (training uses seeds < 1000000, validation 1000000..1000005), 160x128 (twice the training size), 5 views.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-data_cache/eval}
N=${2:-20}
for kind in object indoor outdoor; do
    for k in $(seq 0 $((N - 1))); do
        seed=$((2000000 + k))
        dir="$OUT/${kind}_${seed}"
        [ -d "$dir" ] || .venv/bin/nr2 synth "$dir" --seed "$seed" --kind "$kind" --views 5 --size 160x128 >/dev/null
    done
done
echo "$OUT"
