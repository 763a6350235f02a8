"""Real-photo textures and photometric changes at training time; a run started from another run's state."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image

from mvs.errors import ConfigError
from mvs.model.config import NR2Config
from mvs.synth import generate_sample
from mvs.synth.photo_textures import PhotoBank, PhotoTexture
from mvs.training.config import TrainConfig
from mvs.training.photometric import photometric_jitter
from mvs.training.trainer import Trainer


def _photos(root, n: int = 2, size: int = 160) -> None:
    """Write n colour 'photographs' (smooth random images) and one 16-bit depth map that must be skipped."""
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for i in range(n):
        coarse = rng.integers(0, 256, size=(size // 16, size // 16, 3), dtype=np.uint8)
        Image.fromarray(coarse).resize((size, size), Image.BILINEAR).save(root / f"photo_{i}.jpg")
    Image.fromarray(rng.integers(0, 5000, size=(size, size), dtype=np.uint16)).save(root / "frame.depth.png")


def test_photo_bank_crops_colour_photos_and_skips_depth_maps(tmp_path) -> None:
    _photos(tmp_path / "p")
    bank = PhotoBank.from_dirs([tmp_path / "p"], crop=64, crops_per_image=3)
    assert len(bank) == 6 and {t.source for t in bank.textures} == {"photo_0.jpg", "photo_1.jpg"}
    assert [lvl.shape for lvl in bank.textures[0].levels][:3] == [(64, 64, 3), (32, 32, 3), (16, 16, 3)]
    only_one = PhotoBank.from_dirs([tmp_path / "p"], exclude=["photo_1*"], crop=64, crops_per_image=1)
    assert len(only_one) == 1
    with pytest.raises(ConfigError, match="does not exist"):
        PhotoBank.from_dirs([tmp_path / "missing"])
    with pytest.raises(ConfigError, match="no colour photograph"):
        PhotoBank.from_dirs([tmp_path / "p"], crop=256)


def test_photo_texture_samples_the_crop_and_blurs_with_the_footprint() -> None:
    rng = np.random.default_rng(1)
    crop = rng.integers(0, 256, size=(32, 32, 3), dtype=np.uint8)
    tex = PhotoTexture.from_srgb(crop)
    # Texel centres at level 0 return the texel; mirrored beyond the crop.
    u = (np.array([3, 10]) + 0.5) / 32
    v = (np.array([5, 20]) + 0.5) / 32
    fine = tex.sample(u, v, np.full(2, 1e-4))
    np.testing.assert_allclose(fine, tex.levels[0][[5, 20], [3, 10]], atol=1e-6)
    np.testing.assert_allclose(tex.sample(2.0 - u, v, np.full(2, 1e-4)), fine, atol=1e-5)
    # A footprint of the whole crop reads the coarsest level: nearly the crop's mean.
    coarse = tex.sample(u, v, np.full(2, 1.0))
    assert np.abs(coarse - tex.levels[0].mean((0, 1))).max() < 0.1
    with pytest.raises(ConfigError, match="power of two"):
        PhotoTexture.from_srgb(crop[:24, :24])


def test_photo_textures_change_appearance_not_geometry(tmp_path) -> None:
    _photos(tmp_path / "p")
    bank = PhotoBank.from_dirs([tmp_path / "p"], crop=64)
    plain = generate_sample(11, "indoor", views=3, size=(48, 32))
    photo = generate_sample(11, "indoor", views=3, size=(48, 32), photos=bank, photo_share=1.0)
    again = generate_sample(11, "indoor", views=3, size=(48, 32), photos=bank, photo_share=1.0)
    np.testing.assert_array_equal(plain.gt_depths, photo.gt_depths)
    assert [c.cam_T_world.tolist() for c in plain.cameras] == [c.cam_T_world.tolist() for c in photo.cameras]
    assert np.abs(plain.images.astype(int) - photo.images.astype(int)).mean() > 5
    np.testing.assert_array_equal(photo.images, again.images)  # a function of (seed, bank)


def test_photometric_jitter_changes_views_independently_and_darkens_the_background() -> None:
    rng = np.random.default_rng(2)
    images = np.full((3, 20, 30, 3), 128, dtype=np.uint8)
    gt = np.ones((3, 20, 30), dtype=np.float32)
    gt[:, :, :10] = 0  # background on the left
    out = photometric_jitter(images, gt, rng, dark_background=True)
    assert out.shape == images.shape and out.dtype == np.uint8
    means = out[:, :, 10:].reshape(3, -1).mean(1)
    assert np.ptp(means) > 1  # exposure differs between views
    assert (out[:, :, :10].reshape(3, -1).mean(1) < 0.5 * means).all()
    lit = photometric_jitter(images, gt, np.random.default_rng(2), dark_background=False)
    assert np.abs(lit[:, :, :10].astype(int) - lit[:, :, 10:20].astype(int)).mean() < 10


TINY = TrainConfig(model=NR2Config(block_size=4), steps=2, size=(32, 24), num_views=3, num_depth=8,
                   scene_views=3, pool_size=2, val_scenes=1, val_every=100, checkpoint_every=1, log_every=1,
                   precision="fp32", device="cpu")


def test_a_run_starts_from_another_runs_state_at_a_new_resolution(tmp_path) -> None:
    parent = Trainer(TINY, tmp_path / "parent", tmp_path / "cache")
    parent.run()
    _photos(tmp_path / "p")
    child_cfg = TINY.with_overrides(size=(48, 32), num_views=3, num_depth=12, lr=3e-4,
                                    photo_dirs=(str(tmp_path / "p"),), photo_share=0.5, photometric=1.0,
                                    dark_background=0.5)
    child = Trainer(child_cfg, tmp_path / "child", tmp_path / "cache")
    assert child.init_from(tmp_path / "parent" / "state.pt") == 2
    for (name, a), b in zip(parent.model.state_dict().items(), child.model.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    assert child.optimizer.param_groups[0]["lr"] == pytest.approx(3e-4)
    child.run(max_steps=1)
    assert child.step == 1 and child.cache.photos is not None and child.val_cache.photos is None
    log = [json.loads(line) for line in (tmp_path / "child" / "log.jsonl").read_text().splitlines()]
    assert log[0]["init_from"].endswith("state.pt") and log[0]["parent_step"] == 2
    other = Trainer(TINY.with_overrides(model_non_local=False), tmp_path / "x", tmp_path / "cache")
    with pytest.raises(ConfigError, match="different network"):
        other.init_from(tmp_path / "parent" / "state.pt")


def test_photo_options_are_checked() -> None:
    with pytest.raises(ConfigError, match="photo_dirs"):
        TrainConfig(photo_share=0.5)
    with pytest.raises(ConfigError, match="photometric"):
        TrainConfig(photometric=1.5)
    cfg = TrainConfig(photo_dirs=("a",), photo_share=0.2, photo_exclude=("x*",))
    assert TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_a_photo_material_is_a_function_of_the_surface_point_and_averages_out_far_away() -> None:
    import dataclasses

    from mvs.synth.textures import albedo, random_material

    rng = np.random.default_rng(4)
    crop = rng.integers(0, 256, size=(64, 64, 3), dtype=np.uint8)
    mat = dataclasses.replace(random_material(rng, 0.5, "fbm"), pattern="photo", photo=PhotoTexture.from_srgb(crop))
    pts = rng.uniform(-2, 2, (4000, 3))
    normals = np.tile([0.0, 0.0, 1.0], (4000, 1))
    normals[::2] = [1.0, 0.0, 0.0]
    a = albedo(mat, pts, normals, np.full(4000, 0.002))
    np.testing.assert_array_equal(albedo(mat, pts[::-1], normals[::-1], np.full(4000, 0.002)), a[::-1])
    assert a.std(axis=0).max() > 0.05
    assert albedo(mat, pts, normals, np.full(4000, 50.0)).std(axis=0).max() < 0.01
    with pytest.raises(ConfigError, match="photo"):
        dataclasses.replace(mat, photo=None)


def test_a_time_budget_saves_the_state_between_step_checkpoints(tmp_path) -> None:
    for seconds, saved_after_step_1 in ((1e-9, True), (0.0, False)):
        cfg = TINY.with_overrides(steps=2, checkpoint_every=100, checkpoint_seconds=seconds)
        trainer = Trainer(cfg, tmp_path / f"run{seconds}", tmp_path / "cache")
        seen = []  # on_step runs before the loop's save of that step: at step 2 it sees step 1's save
        trainer.run(on_step=lambda s, t=trainer, seen=seen: seen.append((s.step, t.state_path.is_file())))
        assert seen == [(1, False), (2, saved_after_step_1)]
        assert trainer.state_path.is_file()  # the end of the run always saves
    with pytest.raises(ConfigError, match="checkpoint_seconds"):
        TINY.with_overrides(checkpoint_seconds=-1.0)


def test_the_continued_recipe_parses_and_starts_from_the_committed_state() -> None:
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    cfg = TrainConfig.from_file(root / "configs" / "train_full_160.toml")
    parent = TrainConfig.from_file(root / "configs" / "train_full.toml")
    assert cfg.size[0] >= 160 and cfg.size[1] >= 128 and cfg.num_views == 5 and cfg.num_depth > 48
    assert cfg.model == parent.model  # the same network: the parent's state loads
    assert (root / cfg.init_from).is_file()


def test_the_committed_state_of_the_old_layout_initialises_a_run(tmp_path) -> None:
    """training_runs/full/state.pt predates the bias-free head: its weights and Adam moments migrate."""
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    cfg = TrainConfig.from_file(root / "configs" / "train_full_160.toml").with_overrides(
        device="cpu", photo_dirs=(), photo_share=0.0)
    payload = torch.load(root / cfg.init_from, map_location="cpu", weights_only=True)
    assert "regularizer.head.bias" in payload["model"]  # the old layout, as committed
    child = Trainer(cfg, tmp_path / "child", tmp_path / "cache")
    assert child.init_from(root / cfg.init_from) == int(payload["step"])
    for name, value in child.model.state_dict().items():
        assert torch.equal(value, payload["model"][name]), name
    moments = [child.optimizer.state[p]["exp_avg"] for p in child.model.parameters()]
    assert len(moments) == len(list(child.model.parameters())) and all(m.abs().sum() > 0 for m in moments)
