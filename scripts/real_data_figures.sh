#!/usr/bin/env bash
# Depth maps of the shipped model on the two real photo sets of ../shared/data, for docs/MODEL.md.
# Usage: bash scripts/real_data_figures.sh [CHECKPOINT]   (default: the shipped model)
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${NR2_REAL_DATA:-../shared/data}
CK=()
[ $# -ge 1 ] && CK=(--checkpoint "$1")
W=data_cache/real
mkdir -p "$W" docs/images
.venv/bin/nr2 import middlebury "$DATA/middlebury_templeSparseRing" --out "$W/temple" --force >/dev/null
.venv/bin/nr2 import strecha "$DATA/strecha_fountain-P11" --out "$W/fountain" --max-dim 768 \
    --depth-range 4 15 --force >/dev/null
.venv/bin/nr2 reconstruct "$W/temple" --out "$W/temple_out" --views 0,5 --max-dim 320 --num-depth 128 \
    --no-skip "${CK[@]}"
.venv/bin/nr2 reconstruct "$W/fountain" --out "$W/fountain_out" --views 0,5 --max-dim 384 --num-depth 128 \
    --no-skip "${CK[@]}"
.venv/bin/python scripts/preview_montage.py "$W/temple" "$W/temple_out" 0,5 docs/images/real_temple.png
.venv/bin/python scripts/preview_montage.py "$W/fountain" "$W/fountain_out" 0,5 docs/images/real_fountain.png
