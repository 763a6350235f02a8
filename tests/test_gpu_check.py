"""benchmarks/gpu_check.sh in its CPU dry-run mode: the same steps as on a GPU machine, tiny sizes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_gpu_check_dry_run_writes_its_results(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHON": sys.executable, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(["bash", str(ROOT / "benchmarks" / "gpu_check.sh"), "--dry-run", str(tmp_path)],
                          capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    report = json.loads((tmp_path / "gpu_benchmark.json").read_text())
    assert report["device"] == "cpu" and report["size"] == "64x48" and report["D"] == 16 and report["views"] == 3
    assert [r["precision"] for r in report["rows"]] == ["fp32", "bf16"]
    fp32, bf16 = report["rows"]
    assert fp32["fast_engine"] and bf16["fast_engine"] and bf16["engine_precision"] == "bf16"
    for r in report["rows"]:
        assert r["seconds"] > 0 and r["peak_gb"] > 0 and 0 <= r["abs_rel"] < 10
    assert "x paper's 16.65 s" in (tmp_path / "gpu_benchmark.md").read_text()
    tests = (tmp_path / "cuda_tests.txt").read_text()
    assert "skipped" in tests or "passed" in tests
