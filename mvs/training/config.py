"""Training configuration: a frozen dataclass stored in every training state and checkpoint."""

from __future__ import annotations

import json
import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from mvs.errors import ConfigError
from mvs.model.config import NR2Config
from mvs.model.loss import LOSS_TARGETS

KINDS = ("object", "indoor", "outdoor")
EVAL_SEED_OFFSET = 1_000_000
"""Validation and evaluation scenes use seeds >= this; training seeds stay below, so they never meet."""


@dataclass(frozen=True)
class TrainConfig:
    """The training recipe (the paper's, scaled to the hardware).

    Attributes:
        model: the network's config.
        steps: optimiser steps in total.
        batch_size: samples per step.
        lr: Adam learning rate (paper: 1e-3); decayed by ``lr_gamma`` every ``lr_decay_every`` steps.
        size: (W, H) of training images (multiples of 8).
        num_views: N, images per sample (reference + N-1 sources).
        num_depth: D, depth planes per sample, uniform in inverse depth (deliberately fewer than a reconstruction's
            :data:`mvs.params.NUM_DEPTH`: training samples are small and the weights do not depend on D).
        num_depth_max: 0 for D = ``num_depth`` at every step; otherwise each step draws D uniformly from
            ``num_depth .. num_depth_max`` (a curriculum over the planes per disparity: the network is tuned
            to the spacing it was trained at, docs/MODEL.md; validation keeps ``num_depth``).
        scene_views: views rendered per generated scene (samples pick a reference and sources among them).
        kinds: scene kinds of the training pool, cycled by seed; repeat a kind to weight it (validation cycles
            through the distinct kinds, in order).
        train_seed: first training seed; scene seeds are train_seed + k, k < pool_size.
        pool_size: distinct training scenes (cached on disk after first use).
        val_seed: first validation seed (>= EVAL_SEED_OFFSET). val_scenes: held-out scenes per validation.
        val_every / checkpoint_every / log_every: in steps.
        checkpoint_seconds: also save the state when this much training wall time has passed since the last
            save (0 = only by steps): on a shared machine a step may take minutes.
        precision: "auto", "fp32", "bf16", "fp16".
        device: "auto", "cpu", "cuda".
        threads: torch CPU threads (0 = leave torch's default).
        random_sweep: pick the sweep direction at random per sample (paper), else always forward.
        seed: seed of the sampling and initialisation RNGs.
        photo_dirs: directories of real photographs whose crops texture the generated scenes (read at
            training time from outside the repository, never copied into it); empty = procedural only.
        photo_exclude: file-name glob patterns under ``photo_dirs`` to leave out (frames kept for evaluation).
        photo_share: probability that a material of a training scene becomes a photo crop.
        photometric: probability that a sample gets per-view exposure, gamma, white-balance and
            vignetting changes (:mod:`mvs.training.photometric`).
        dark_background: probability that a sample's pixels without ground truth are darkened to near
            black (objects on a black background, as in Middlebury's temple).
        init_from: a ``state.pt`` of an earlier run whose weights and Adam moments start this run when
            its folder has no state yet (resolution, views and planes may differ; the layout may not).
        loss_target: ``"nearest"`` (the paper: cross-entropy against the plane nearest the ground truth) or
            ``"two_hot"`` (the mass split between the two bracketing planes, so the probabilities learn the
            sub-plane position; :mod:`mvs.model.loss`).
    """

    model: NR2Config = field(default_factory=NR2Config)
    steps: int = 4000
    batch_size: int = 1
    lr: float = 1e-3
    lr_gamma: float = 0.9
    lr_decay_every: int = 1000
    size: tuple[int, int] = (80, 64)
    num_views: int = 3
    num_depth: int = 48
    num_depth_max: int = 0
    scene_views: int = 5
    kinds: tuple[str, ...] = KINDS
    train_seed: int = 0
    pool_size: int = 4000
    val_seed: int = EVAL_SEED_OFFSET
    val_scenes: int = 6
    val_every: int = 250
    checkpoint_every: int = 50
    log_every: int = 10
    checkpoint_seconds: float = 0.0
    precision: str = "auto"
    device: str = "auto"
    threads: int = 0
    random_sweep: bool = True
    seed: int = 0
    photo_dirs: tuple[str, ...] = ()
    photo_exclude: tuple[str, ...] = ()
    photo_share: float = 0.0
    photometric: float = 0.0
    dark_background: float = 0.0
    init_from: str = ""
    loss_target: str = "nearest"

    def __post_init__(self) -> None:
        w, h = self.size
        if w % 8 or h % 8 or w < 16 or h < 16:
            raise ConfigError(f"training size must be multiples of 8 and >= 16, got {w}x{h}")
        if self.num_views < 2 or self.scene_views < self.num_views:
            raise ConfigError(f"need 2 <= num_views ({self.num_views}) <= scene_views ({self.scene_views})")
        if self.train_seed + self.pool_size > EVAL_SEED_OFFSET:
            raise ConfigError(f"training seeds must stay below {EVAL_SEED_OFFSET} (evaluation seeds)")
        if self.val_seed < EVAL_SEED_OFFSET:
            raise ConfigError(f"val_seed must be >= {EVAL_SEED_OFFSET} so validation never shares training seeds")
        unknown = [k for k in self.kinds if k not in KINDS]
        if unknown or not self.kinds:
            raise ConfigError(f"kinds must be a non-empty subset of {KINDS}, got {self.kinds}")
        for name in ("steps", "batch_size", "num_depth", "pool_size", "val_every", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.num_depth_max and self.num_depth_max < self.num_depth:
            raise ConfigError(f"num_depth_max ({self.num_depth_max}) must be 0 or >= num_depth ({self.num_depth})")
        for name in ("photo_share", "photometric", "dark_background"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"{name} must be a probability in [0, 1], got {getattr(self, name)}")
        if self.photo_share > 0 and not self.photo_dirs:
            raise ConfigError("photo_share > 0 needs photo_dirs (directories of real photographs)")
        if not self.checkpoint_seconds >= 0:
            raise ConfigError(f"checkpoint_seconds must be >= 0, got {self.checkpoint_seconds}")
        if self.loss_target not in LOSS_TARGETS:
            raise ConfigError(f"loss_target must be one of {LOSS_TARGETS}, got {self.loss_target!r}")
        if not self.lr > 0:
            raise ConfigError(f"lr must be > 0, got {self.lr}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["model"] = self.model.to_dict()
        d["size"] = list(self.size)
        d["kinds"] = list(self.kinds)
        d["photo_dirs"] = list(self.photo_dirs)
        d["photo_exclude"] = list(self.photo_exclude)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(f"unknown training config keys {unknown}; known: {sorted(names)}")
        data = dict(data)
        if "model" in data:
            data["model"] = NR2Config.from_dict(data["model"])
        if "size" in data:
            data["size"] = tuple(int(v) for v in data["size"])
        for name in ("kinds", "photo_dirs", "photo_exclude"):
            if name in data:
                data[name] = tuple(data[name])
        return cls(**data)

    @classmethod
    def from_file(cls, path: str | Path) -> TrainConfig:
        """Read a ``.toml`` or ``.json`` file (a ``[model]`` table holds the network's config)."""
        path = Path(path)
        try:
            text = path.read_text()
            data = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
        except (OSError, ValueError) as exc:
            raise ConfigError(f"{path}: cannot read training config ({exc})") from exc
        try:
            return cls.from_dict(data)
        except (ConfigError, TypeError) as exc:
            raise ConfigError(f"{path}: {exc}") from exc

    def with_overrides(self, **kwargs: Any) -> TrainConfig:
        """A copy with some fields replaced (``model_*`` keys replace fields of the network config)."""
        model_kw = {k[len("model_"):]: v for k, v in kwargs.items() if k.startswith("model_")}
        rest = {k: v for k, v in kwargs.items() if not k.startswith("model_")}
        model = replace(self.model, **model_kw) if model_kw else self.model
        return replace(self, model=model, **rest)
