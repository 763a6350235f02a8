"""Training: resumable to the bit, checkpoints that load, configs that refuse shared seeds."""

from __future__ import annotations

import json

import pytest
import torch

from mvs.errors import ConfigError
from mvs.model.checkpoint import load_model
from mvs.model.config import NR2Config
from mvs.training.config import EVAL_SEED_OFFSET, TrainConfig
from mvs.training.trainer import Trainer

TINY = TrainConfig(
    model=NR2Config(block_size=4),
    steps=4,
    size=(32, 24),
    num_views=3,
    num_depth=8,
    scene_views=3,
    pool_size=3,
    val_scenes=1,
    val_every=2,
    checkpoint_every=2,
    log_every=1,
    precision="fp32",
    device="cpu",
)


def test_resumed_training_equals_uninterrupted_training(tmp_path) -> None:
    straight = Trainer(TINY, tmp_path / "a", tmp_path / "cache")
    straight.run()
    first = Trainer(TINY, tmp_path / "b", tmp_path / "cache")
    first.run(max_steps=2)
    second = Trainer(TINY, tmp_path / "b", tmp_path / "cache")
    assert second.resume() and second.step == 2
    second.run()
    assert second.step == 4
    for (name, a), b in zip(straight.model.state_dict().items(), second.model.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    log = [json.loads(line) for line in (tmp_path / "b" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log if "loss" in r] == [1, 2, 3, 4]
    assert any("validation" in r for r in log)
    assert (tmp_path / "b" / "val" / "step_000004.png").is_file()


def test_trainer_checkpoint_loads_with_weights_only(tmp_path) -> None:
    trainer = Trainer(TINY, tmp_path / "run", tmp_path / "cache")
    trainer.run(max_steps=1)
    model, meta = load_model(tmp_path / "run" / "model.pt", expected=TINY.model)
    assert meta["trained_steps"] == 1
    assert TrainConfig.from_dict(json.loads(meta["train_config"])) == TINY


def test_resume_refuses_a_different_recipe(tmp_path) -> None:
    Trainer(TINY, tmp_path / "run", tmp_path / "cache").run(max_steps=1)
    other = Trainer(TINY.with_overrides(lr=5e-4), tmp_path / "run", tmp_path / "cache")
    with pytest.raises(ConfigError, match="lr"):
        other.resume()
    longer = Trainer(TINY.with_overrides(steps=10), tmp_path / "run", tmp_path / "cache")
    assert longer.resume() and longer.step == 1


def test_stop_request_saves_the_state(tmp_path) -> None:
    trainer = Trainer(TINY.with_overrides(checkpoint_every=100), tmp_path / "run", tmp_path / "cache")
    trainer.run(on_step=lambda s: setattr(trainer, "stop_requested", True))
    assert trainer.step == 1
    again = Trainer(TINY, tmp_path / "run", tmp_path / "cache")
    assert again.resume() and again.step == 1


def test_training_and_evaluation_seeds_never_meet() -> None:
    with pytest.raises(ConfigError, match="val_seed"):
        TrainConfig(val_seed=5)
    with pytest.raises(ConfigError, match="below"):
        TrainConfig(train_seed=EVAL_SEED_OFFSET - 10, pool_size=100)
    with pytest.raises(ConfigError, match="unknown"):
        TrainConfig.from_dict({"stepz": 3})


def test_config_files_in_the_repository_parse() -> None:
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent / "configs"
    full = TrainConfig.from_file(root / "train_full.toml")
    base = TrainConfig.from_file(root / "train_baseline.toml")
    assert full.model.non_local and not base.model.non_local
    assert full.with_overrides(model_non_local=False) == base


def test_a_plane_count_range_draws_d_per_step_reproducibly(tmp_path, monkeypatch) -> None:
    import mvs.training.trainer as trainer_module

    seen: list[int] = []
    real = trainer_module.batch_depths
    monkeypatch.setattr(trainer_module, "batch_depths",
                        lambda batch, num_depth, device: seen.append(num_depth) or real(batch, num_depth, device))
    cfg = TINY.with_overrides(num_depth=6, num_depth_max=12, steps=6, val_every=100)
    Trainer(cfg, tmp_path / "a", tmp_path / "cache").run()
    first = list(seen)
    train, val = first[:6], first[6:]  # the run ends with a validation, at num_depth
    assert all(6 <= d <= 12 for d in train) and len(set(train)) > 1
    assert val and set(val) == {6}
    seen.clear()
    Trainer(cfg, tmp_path / "b", tmp_path / "cache").run()
    assert seen == first  # the run's seed decides the draws
    seen.clear()
    Trainer(TINY.with_overrides(val_every=100), tmp_path / "c", tmp_path / "cache").run()
    assert set(seen) == {TINY.num_depth}
    with pytest.raises(ConfigError, match="num_depth_max"):
        TrainConfig(num_depth=48, num_depth_max=32)


def test_the_loss_target_reaches_the_trainer_and_is_part_of_the_recipe(tmp_path, monkeypatch) -> None:
    import mvs.training.trainer as trainer_module

    targets: list[str] = []
    real = trainer_module.depth_cross_entropy
    monkeypatch.setattr(trainer_module, "depth_cross_entropy",
                        lambda logits, gt, depths, target: targets.append(target) or real(logits, gt, depths, target))
    cfg = TINY.with_overrides(loss_target="two_hot", val_every=100)
    Trainer(cfg, tmp_path / "run", tmp_path / "cache").run(max_steps=1)
    assert targets == ["two_hot"]
    with pytest.raises(ConfigError, match="loss_target"):
        Trainer(TINY, tmp_path / "run", tmp_path / "cache").resume()  # a run keeps its target
    with pytest.raises(ConfigError, match="loss_target"):
        TrainConfig(loss_target="soft")
    older = {k: v for k, v in TINY.to_dict().items() if k != "loss_target"}  # a state saved before the option
    assert TrainConfig.from_dict(older).loss_target == "nearest"


def test_a_repeated_kind_weights_the_training_pool_but_not_the_validation_scenes(tmp_path) -> None:
    from mvs.training.data import kind_of

    weighted = TINY.with_overrides(kinds=("object", "indoor", "outdoor", "outdoor"), val_scenes=4)
    plain = TINY.with_overrides(val_scenes=4)
    pool = [kind_of(weighted, weighted.train_seed + k) for k in range(8)]
    assert pool.count("outdoor") == 4 and pool.count("object") == 2
    trainers = [Trainer(cfg, tmp_path / name, tmp_path / "cache") for cfg, name in ((weighted, "w"), (plain, "p"))]
    seeds = range(weighted.val_seed, weighted.val_seed + 4)
    kinds = [[kind_of(t.val_cache.cfg, s) for s in seeds] for t in trainers]
    assert kinds[0] == kinds[1] == [kind_of(plain, s) for s in seeds]
    assert set(kinds[0]) == {"object", "indoor", "outdoor"}
