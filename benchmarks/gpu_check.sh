#!/usr/bin/env bash
# The GPU check of issue 10, one script for a fresh CUDA machine (H100/H200), about 10 minutes:
# uses the machine's own python3 with its CUDA build of PyTorch (the machine reaches no network), runs the
# CUDA-marked tests, then benchmarks 800x576, D = 256, 7 views per reference, fp32, bf16
# and fp16: seconds and peak GPU memory per view against the paper's 16.65 s / 3.4 GB.
#
#   bash benchmarks/gpu_check.sh [OUT_DIR]            # on the GPU machine (OUT_DIR default: $OUT or ./gpu_check)
#   bash benchmarks/gpu_check.sh --dry-run OUT_DIR    # on the CPU: same steps, this venv, tiny sizes
#
# Results: OUT_DIR/cuda_tests.txt, OUT_DIR/gpu_benchmark.json, OUT_DIR/gpu_benchmark.md.
set -euo pipefail
cd "$(dirname "$0")/.."
DRY=0
if [ "${1:-}" = "--dry-run" ]; then DRY=1; shift; fi
OUT_DIR=${1:-${OUT:-gpu_check}}
mkdir -p "$OUT_DIR"
if [ "$DRY" = 1 ]; then
    PY=${PYTHON:-.venv/bin/python}
    DEVICE=cpu SIZE=64x48 DEPTH=16 VIEWS=3 PRECISIONS=fp32,bf16
else
    # The lent machines have no network: their own python3 holds PyTorch with CUDA (2.11 when last read, not
    # the pinned CPU build) and pytest, but no open3d, so generated scenes take the PyTorch ray caster there.
    PY=python3
    export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
    "$PY" -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'; print(torch.__version__, torch.cuda.get_device_name())"
    DEVICE=cuda SIZE=800x576 DEPTH=256 VIEWS=7 PRECISIONS=fp32,bf16,fp16
fi
echo "== CUDA-marked tests" >&2
set +e
"$PY" -m pytest -m cuda -q -p no:cacheprovider tests/test_cuda.py 2>&1 | tee "$OUT_DIR/cuda_tests.txt"
status=${PIPESTATUS[0]}
set -e
if [ "$status" -ne 0 ]; then echo "CUDA tests failed ($status)" >&2; exit "$status"; fi
echo "== benchmark $SIZE D=$DEPTH views=$VIEWS on $DEVICE" >&2
timeout 420 "$PY" benchmarks/gpu_benchmark.py --device "$DEVICE" --size "$SIZE" --depth "$DEPTH" --views "$VIEWS" \
    --precisions "$PRECISIONS" --out "$OUT_DIR/gpu_benchmark.json" --markdown "$OUT_DIR/gpu_benchmark.md"
