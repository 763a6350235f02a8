"""The training loop: resumable (model, optimiser, schedule, step, config, RNG), logged, validated.

A run folder holds::

    state.pt        everything needed to resume (written atomically every ``checkpoint_every`` steps)
    model.pt        the latest weights + config as an inference checkpoint
    log.jsonl       one line per logged step and per validation
    val/step_{k:06d}.png  held-out validation figure (image | ground truth | prediction | error)
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mvs.device import resolve_device
from mvs.errors import ConfigError
from mvs.inference import OnlineWTA, index_to_depth, sweep_hypotheses
from mvs.metrics.scores import DepthScores, depth_scores
from mvs.model.checkpoint import migrate_optimizer_state, migrate_state_dict, save_checkpoint
from mvs.model.features import standardize_images
from mvs.model.loss import depth_cross_entropy, depth_to_bin
from mvs.model.nr2net import NR2Net, build_model
from mvs.model.precision import autocast, resolve_precision
from mvs.params import REFINE_RADIUS
from mvs.synth.photo_textures import PhotoBank
from mvs.training.config import TrainConfig
from mvs.training.data import Batch, SceneCache, make_batch

STATE_VERSION = 1
RESUMABLE_CHANGES = ("steps", "val_every", "checkpoint_every", "log_every", "threads", "device", "val_scenes",
                     "init_from", "photo_dirs", "checkpoint_seconds")
"""Fields that may differ between the stored config and the one a run is resumed with."""


@dataclass
class StepStats:
    step: int
    loss: float
    bin_accuracy: float
    lr: float
    seconds: float


def batch_depths(batch: Batch, num_depth: int, device: torch.device) -> torch.Tensor:
    """(B, D) plane depths in each sample's sweep order (forward or backward)."""
    dmin = batch.depth_range[:, 0].to(device)
    dmax = batch.depth_range[:, 1].to(device)
    forward = sweep_hypotheses(dmin, dmax, num_depth, "forward")
    return torch.where(batch.backward.to(device).unsqueeze(1), forward.flip(1), forward)


class Trainer:
    """Owns the model, optimiser and RNG of one run folder."""

    def __init__(self, cfg: TrainConfig, run_dir: str | os.PathLike, cache_dir: str | os.PathLike | None = None,
                 log: Callable[[str], None] | None = None, photos: PhotoBank | None = None) -> None:
        """``photos``: the crops for photo textures (default: built from ``cfg.photo_dirs`` as
        :meth:`photo_bank` builds them; a saved bank serves machines that cannot see the photographs)."""
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.log = log or (lambda _msg: None)
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        self.device = resolve_device(cfg.device)
        self.precision = resolve_precision(cfg.precision, self.device)
        torch.manual_seed(cfg.seed)
        self.model: NR2Net = build_model(cfg.model).to(self.device)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=cfg.lr)
        self.schedule = torch.optim.lr_scheduler.StepLR(self.optimizer, cfg.lr_decay_every, cfg.lr_gamma)
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.device.type == "cuda" and self.precision == "fp16")
        self.rng = np.random.default_rng(cfg.seed)
        self.step = 0
        self.wall_seconds = 0.0
        self.recent: list[StepStats] = []  # the steps since the last log line
        self.stop_requested = False  # set (e.g. by a signal handler) to stop after the current step
        if cfg.photo_share <= 0:
            photos = None
        elif photos is None:
            photos = self.photo_bank(cfg)
            self.log(f"photo textures: {len(photos)} crops from {list(cfg.photo_dirs)}")
        else:
            self.log(f"photo textures: {len(photos)} crops from a saved bank")
        self.cache = SceneCache(cfg, cache_dir, photos)
        # Validation: the plain generator, like the evaluation set, cycling through the distinct kinds in order,
        # so that a config weighting a kind by repeating it validates on the same scenes as its parent.
        self.val_cache = SceneCache(cfg.with_overrides(kinds=tuple(dict.fromkeys(cfg.kinds))), cache_dir)

    def prefill(self, workers: int) -> int:
        """Render every training scene of the pool and every validation scene not cached yet, with ``workers``
        processes (:meth:`SceneCache.prefill`); returns how many were rendered."""
        cfg = self.cfg
        made = self.cache.prefill(range(cfg.train_seed, cfg.train_seed + cfg.pool_size), workers)
        return made + self.val_cache.prefill(range(cfg.val_seed, cfg.val_seed + cfg.val_scenes), workers)

    @staticmethod
    def photo_bank(cfg: TrainConfig) -> PhotoBank:
        """The photo crops of a config: its photographs, exclusions and seed."""
        return PhotoBank.from_dirs(cfg.photo_dirs, exclude=cfg.photo_exclude, seed=cfg.seed)

    # -- state -------------------------------------------------------------------------------------
    @property
    def state_path(self) -> Path:
        return self.run_dir / "state.pt"

    def save_state(self) -> None:
        payload = {
            "state_version": STATE_VERSION,
            "config": self.cfg.to_dict(),
            "step": self.step,
            "wall_seconds": self.wall_seconds,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "schedule": self.schedule.state_dict(),
            "scaler": self.scaler.state_dict(),
            "numpy_rng": json.dumps(self.rng.bit_generator.state),
            "torch_rng": torch.get_rng_state(),
        }
        tmp = self.state_path.with_name("state.pt.tmp")
        torch.save(payload, tmp)
        os.replace(tmp, self.state_path)
        save_checkpoint(self.run_dir / "model.pt", self.model, self.meta())

    def meta(self) -> dict[str, Any]:
        return {
            "trained_steps": self.step,
            "train_wall_seconds": round(self.wall_seconds, 1),
            "train_config": json.dumps(self.cfg.to_dict()),
            "device": str(self.device),
            "precision": self.precision,
            "torch": str(torch.__version__),
        }

    def resume(self) -> bool:
        """Load ``state.pt`` if present; the stored config must match (apart from RESUMABLE_CHANGES)."""
        if not self.state_path.is_file():
            return False
        payload = torch.load(self.state_path, map_location=self.device, weights_only=True)
        stored = TrainConfig.from_dict(payload["config"]).to_dict()
        current = self.cfg.to_dict()
        diff = {k: (stored[k], current[k]) for k in current if k not in RESUMABLE_CHANGES and stored[k] != current[k]}
        if diff:
            raise ConfigError(f"{self.state_path}: cannot resume with a different config: {diff}")
        self.model.load_state_dict(migrate_state_dict(payload["model"]), strict=True)
        names = [n for n, _ in self.model.named_parameters()]
        self.optimizer.load_state_dict(migrate_optimizer_state(payload["optimizer"], payload["model"], names))
        self.schedule.load_state_dict(payload["schedule"])
        self.scaler.load_state_dict(payload["scaler"])
        self.rng.bit_generator.state = json.loads(payload["numpy_rng"])
        torch.set_rng_state(payload["torch_rng"].cpu())
        self.step = int(payload["step"])
        self.wall_seconds = float(payload["wall_seconds"])
        return True

    def init_from(self, path: str | os.PathLike) -> int:
        """Start from another run's ``state.pt``: its weights and Adam moments, this config's schedule.

        The network's layout must match (same parameter names and shapes); resolution, views and planes
        may differ, since the network is fully convolutional and recurrent over planes. Returns the
        parent's step count (logged as ``init_from`` in ``log.jsonl``).
        """
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"init_from: {path} is not a file")
        payload = torch.load(path, map_location=self.device, weights_only=True)
        parent = TrainConfig.from_dict(payload["config"])
        if parent.model != self.cfg.model:
            raise ConfigError(f"init_from: {path} has a different network config ({parent.model} vs {self.cfg.model})")
        self.model.load_state_dict(migrate_state_dict(payload["model"]), strict=True)
        names = [n for n, _ in self.model.named_parameters()]
        self.optimizer.load_state_dict(migrate_optimizer_state(payload["optimizer"], payload["model"], names))
        for group in self.optimizer.param_groups:  # this run's learning rate, not the parent's decayed one
            group["lr"] = self.cfg.lr
            group["initial_lr"] = self.cfg.lr
        parent_step = int(payload["step"])
        self._append_log({"step": 0, "init_from": str(path), "parent_step": parent_step,
                          "parent_wall_seconds": float(payload["wall_seconds"])})
        return parent_step

    def _append_log(self, record: dict[str, Any]) -> None:
        with open(self.run_dir / "log.jsonl", "a") as f:
            f.write(json.dumps(record) + "\n")

    # -- steps -------------------------------------------------------------------------------------
    def step_num_depth(self) -> int:
        """D of the next step: ``num_depth``, or a draw from ``num_depth .. num_depth_max`` (the run's RNG,
        so resumed runs draw the same; a run without the range draws nothing and keeps its data stream)."""
        cfg = self.cfg
        if not cfg.num_depth_max or cfg.num_depth_max == cfg.num_depth:
            return cfg.num_depth
        return int(self.rng.integers(cfg.num_depth, cfg.num_depth_max + 1))

    def train_step(self) -> StepStats:
        cfg = self.cfg
        start = time.perf_counter()
        self.model.train()
        seeds = self.rng.integers(cfg.pool_size, size=cfg.batch_size) + cfg.train_seed
        batch = make_batch([self.cache.get(int(s)) for s in seeds], cfg, self.rng)
        num_depth = self.step_num_depth()
        depths = batch_depths(batch, num_depth, self.device)
        images = standardize_images(batch.images.to(self.device))
        gt = batch.gt_depth.to(self.device)
        with autocast(self.device, self.precision):
            logits = self.model(images, batch.src_P_ref.to(self.device), depths)
        loss = depth_cross_entropy(logits, gt, depths, cfg.loss_target)
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        self.scaler.unscale_(self.optimizer)
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), 10.0)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.schedule.step()
        with torch.no_grad():
            index, valid = depth_to_bin(gt, depths)
            hit = ((logits.argmax(1) - index).abs() <= 1) & valid
            acc = float(hit.sum() / valid.sum().clamp(min=1))
        self.step += 1
        seconds = time.perf_counter() - start
        self.wall_seconds += seconds
        return StepStats(self.step, float(loss.detach()), acc, self.schedule.get_last_lr()[0], seconds)

    @torch.no_grad()
    def validate(self, figure: bool = True) -> dict[str, float]:
        """Depth figures on the held-out validation scenes (seeds >= EVAL_SEED_OFFSET), forward sweep.

        The figures of the winning plane (``abs_rel``, ``within_1``, ...), and the same figures with the
        sub-plane refinement that inference applies (suffix ``_refined``; :data:`mvs.params.REFINE_RADIUS`).
        """
        cfg = self.cfg
        self.model.eval()
        scores, refined_scores, rows = DepthScores(), DepthScores(), []
        for i in range(cfg.val_scenes):
            seed = cfg.val_seed + i
            scene = self.val_cache.get(seed)
            batch = make_batch([scene], cfg.with_overrides(random_sweep=False), np.random.default_rng(seed),
                               augment=False)
            depths = batch_depths(batch, cfg.num_depth, self.device)
            with autocast(self.device, self.precision):
                logits = self.model(standardize_images(batch.images.to(self.device)),
                                    batch.src_P_ref.to(self.device), depths)
            pred = index_to_depth(logits.float().argmax(1).float(), depths)
            scores = scores + depth_scores(pred[0].cpu().numpy(), batch.gt_depth[0].numpy())
            refined = index_to_depth(OnlineWTA.over(logits, REFINE_RADIUS.default).refined_index(), depths)
            refined_scores = refined_scores + depth_scores(refined[0].cpu().numpy(), batch.gt_depth[0].numpy())
            rows.append((batch.images[0, 0].permute(1, 2, 0).numpy(), batch.gt_depth[0].numpy(), pred[0].cpu().numpy()))
        figures = scores.figures()
        figures.update({f"{name}_refined": value for name, value in refined_scores.figures().items()})
        if figure:
            from mvs.training.figures import validation_figure

            out = self.run_dir / "val" / f"step_{self.step:06d}.png"
            validation_figure(rows[:4], out)
        return figures

    def log_validation(self) -> dict[str, float]:
        """Validate at the current step and append the figures to ``log.jsonl``."""
        val = self.validate()
        rec = {"step": self.step, "validation": val}
        self._append_log(rec)
        self.log(json.dumps(rec))
        return val

    def run(self, max_steps: int | None = None, on_step: Callable[[StepStats], None] | None = None) -> list[StepStats]:
        """Train up to ``cfg.steps`` (or ``max_steps`` more steps), checkpointing and validating as configured.

        The state is saved every ``checkpoint_every`` steps, after ``checkpoint_seconds`` of wall time since
        the last save (if set) and when the run stops, so an interrupted run loses at most
        ``checkpoint_every`` steps.
        """
        cfg = self.cfg
        stats: list[StepStats] = []
        end = cfg.steps if max_steps is None else min(cfg.steps, self.step + max_steps)
        last_save = time.monotonic()
        while self.step < end and not self.stop_requested:
            s = self.train_step()
            stats.append(s)
            if on_step is not None:
                on_step(s)
            self.recent.append(s)
            if s.step % cfg.log_every == 0 or s.step == cfg.steps:
                recent, self.recent = self.recent, []
                rec = {
                    "step": s.step,
                    "loss": round(float(np.mean([r.loss for r in recent])), 5),
                    "bin_accuracy": round(float(np.mean([r.bin_accuracy for r in recent])), 4),
                    "lr": s.lr,
                    "sec_per_step": round(float(np.mean([r.seconds for r in recent])), 3),
                    "wall_seconds": round(self.wall_seconds, 1),
                }
                self._append_log(rec)
                self.log(json.dumps(rec))
            if s.step % cfg.val_every == 0 or s.step == cfg.steps:
                self.log_validation()
            overdue = cfg.checkpoint_seconds > 0 and time.monotonic() - last_save >= cfg.checkpoint_seconds
            if s.step % cfg.checkpoint_every == 0 or s.step == end or self.stop_requested or overdue:
                self.save_state()
                last_save = time.monotonic()
        return stats
