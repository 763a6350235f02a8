"""scripts/gpu_train.sh, dry-run on the CPU: the device call's steps (saved photo bank, parallel prefill with the
PyTorch ray caster, training stopped at the time limit with its state saved, the run folder copied to $OUT)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from test_photo_training import _photos

from mvs.model.config import NR2Config
from mvs.training.config import TrainConfig

ROOT = Path(__file__).resolve().parents[1]


def _run(*args: str, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", "scripts/gpu_train.sh", *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=600)


@pytest.mark.slow
def test_the_gpu_training_script_stops_at_its_limit_and_brings_the_run_back(tmp_path) -> None:
    _photos(tmp_path / "p")
    cfg = TrainConfig(model=NR2Config(block_size=4), steps=100000, size=(32, 24), num_views=3, num_depth=8,
                      scene_views=3, pool_size=3, val_scenes=1, val_every=100000, checkpoint_every=100000,
                      log_every=1, precision="fp32", device="cpu", photo_dirs=(str(tmp_path / "p"),),
                      photo_share=0.5)
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(cfg.to_dict()))
    bank = tmp_path / "bank.npz"
    code = "import sys; from nr2_cli.app import main; sys.argv = ['nr2', *sys.argv[1:]]; main()"
    made = subprocess.run([sys.executable, "-c", code, "train", "-c", str(config), "--save-photo-bank", str(bank)],
                          capture_output=True, text=True, timeout=300)
    assert made.returncode == 0, made.stderr
    env = {**os.environ, "OUT": str(tmp_path / "out"), "NR2_PHOTO_BANK": str(bank),
           "NR2_GPU_CACHE": str(tmp_path / "cache"), "PYTHON": sys.executable}
    run_dir = tmp_path / "runs" / "gpu"
    bad = _run("--dry-run", str(config), str(run_dir), "soon", env=env)
    assert bad.returncode == 2 and "SECONDS must be a whole number" in bad.stderr
    out = _run("--dry-run", str(config), str(run_dir), "40", env=env)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "ray casting: torch" in out.stdout and "prefill: 4 scenes rendered with 2 processes" in out.stdout
    assert "signal 15: saving the state after this step" in out.stdout
    back = tmp_path / "out" / str(run_dir).lstrip("/")
    state = torch.load(back / "state.pt", weights_only=False, map_location="cpu")
    steps = [json.loads(line) for line in (back / "log.jsonl").read_text().splitlines() if '"loss"' in line]
    assert state["step"] >= 1 and steps[-1]["step"] <= state["step"]
    assert (tmp_path / "out" / "train.log").is_file()
