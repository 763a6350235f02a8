"""Training where the photographs are not (a saved photo bank) and rendering would keep an accelerator waiting
(a scene cache filled by parallel workers): the same scenes, the same steps."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from test_photo_training import _photos

from mvs.errors import ConfigError
from mvs.model.config import NR2Config
from mvs.synth.photo_textures import PhotoBank
from mvs.training.config import TrainConfig
from mvs.training.data import SceneCache, make_scene
from mvs.training.trainer import Trainer

TINY = TrainConfig(model=NR2Config(block_size=4), steps=2, size=(32, 24), num_views=3, num_depth=8, scene_views=3,
                   pool_size=3, val_scenes=1, val_every=100, checkpoint_every=1, log_every=1, precision="fp32",
                   device="cpu")


def _cfg(photos) -> TrainConfig:
    return TINY.with_overrides(photo_dirs=(str(photos),), photo_share=0.5, photometric=0.5)


def test_a_saved_photo_bank_loads_the_same_textures(tmp_path) -> None:
    _photos(tmp_path / "p")
    bank = PhotoBank.from_dirs([tmp_path / "p"], crop=64, crops_per_image=3, seed=4)
    bank.save(tmp_path / "bank.npz")
    again = PhotoBank.load(tmp_path / "bank.npz")
    assert len(again) == len(bank) == 6
    for a, b in zip(bank.textures, again.textures, strict=True):
        assert a.source == b.source and len(a.levels) == len(b.levels)
        assert all(np.array_equal(x, y) for x, y in zip(a.levels, b.levels, strict=True))
    with pytest.raises(ConfigError, match="does not exist"):
        PhotoBank.load(tmp_path / "missing.npz")
    np.savez(tmp_path / "other.npz", crops=np.zeros((2, 8, 8), dtype=np.uint8), sources=np.array(["a", "b"]))
    with pytest.raises(ConfigError, match=r"other\.npz: crops must be"):
        PhotoBank.load(tmp_path / "other.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ConfigError, match="junk.npz: not a file written by PhotoBank.save"):
        PhotoBank.load(tmp_path / "junk.npz")


def test_parallel_prefill_renders_the_scenes_rendering_on_demand_would(tmp_path) -> None:
    _photos(tmp_path / "p")
    cfg = _cfg(tmp_path / "p")
    bank = Trainer.photo_bank(cfg)
    cache = SceneCache(cfg, tmp_path / "cache", bank)
    assert cache.prefill(range(3), workers=2) == 3
    assert cache.prefill(range(3), workers=2) == 0 and cache.missing(range(4)) == [3]
    assert not list((tmp_path / "cache").glob("*tmp*")) and not list((tmp_path / "cache").glob(".photo_bank*"))
    for seed in range(3):
        expected = make_scene(cfg, seed, bank)
        got = cache.get(seed)
        for name, value in expected.__dict__.items():
            np.testing.assert_array_equal(getattr(got, name), value, err_msg=f"seed {seed}: {name}")
    with pytest.raises(ConfigError, match="workers"):
        cache.prefill(range(5), workers=0)
    with pytest.raises(ConfigError, match="cache folder"):
        SceneCache(cfg, None).prefill(range(3), workers=2)


def _train(*args: str) -> subprocess.CompletedProcess:
    code = "import sys; from nr2_cli.app import main; sys.argv = ['nr2', 'train', *sys.argv[1:]]; main()"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=600)


def test_training_from_a_saved_bank_and_a_prefilled_cache_takes_the_same_steps(tmp_path) -> None:
    _photos(tmp_path / "p")
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(_cfg(tmp_path / "p").to_dict()))
    bank = tmp_path / "new" / "bank.npz"  # its folder is made
    saved = _train("-c", str(config), "--save-photo-bank", str(bank))
    assert saved.returncode == 0, saved.stderr
    assert "photo crops" in saved.stderr + saved.stdout and bank.is_file()
    direct = _train("-c", str(config), "--run-dir", str(tmp_path / "direct"), "--cache-dir", str(tmp_path / "c1"))
    assert direct.returncode == 0, direct.stderr
    offline = _train("-c", str(config), "--run-dir", str(tmp_path / "offline"), "--cache-dir", str(tmp_path / "c2"),
                     "--photo-bank", str(bank), "--prefill-workers", "2",
                     "--photo-dir", str(tmp_path / "nowhere"))  # the bank replaces the photographs
    assert offline.returncode == 0, offline.stderr
    assert "prefill: 4 scenes rendered with 2 processes" in offline.stderr + offline.stdout
    losses = [[r["loss"] for r in map(json.loads, (tmp_path / run / "log.jsonl").read_text().splitlines())
               if "loss" in r] for run in ("direct", "offline")]
    assert len(losses[0]) == 2 and losses[0] == losses[1]
