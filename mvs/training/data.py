"""Training samples drawn from generated scenes, cached on disk by seed."""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mvs.check import require
from mvs.errors import ConfigError
from mvs.geometry import relative_projection
from mvs.io.cams import Camera
from mvs.synth import generate_sample
from mvs.synth.photo_textures import PhotoBank
from mvs.training.config import TrainConfig
from mvs.training.photometric import photometric_jitter


@dataclass
class CachedScene:
    """One generated scene, as arrays.

    Attributes:
        images: (V, H, W, 3) uint8. K: (V, 3, 3). cam_T_world: (V, 4, 4). depth_range: (V, 2).
        gt_depths: (V, H, W) float32, 0 = no ground truth. sources: (V, S) source ids by view index, best first.
    """

    images: np.ndarray
    K: np.ndarray
    cam_T_world: np.ndarray
    depth_range: np.ndarray
    gt_depths: np.ndarray
    sources: np.ndarray

    def camera(self, v: int) -> Camera:
        return Camera(K=self.K[v], cam_T_world=self.cam_T_world[v],
                      depth_min=float(self.depth_range[v, 0]), depth_max=float(self.depth_range[v, 1]))


def kind_of(cfg: TrainConfig, seed: int) -> str:
    """The scene kind of a seed: cycled through ``cfg.kinds``."""
    return cfg.kinds[seed % len(cfg.kinds)]


def make_scene(cfg: TrainConfig, seed: int, photos: PhotoBank | None = None) -> CachedScene:
    """Generate one scene in memory at the training resolution (with ``photos``: real photo textures)."""
    sample = generate_sample(seed, kind=kind_of(cfg, seed), views=cfg.scene_views, size=cfg.size,
                             photos=photos, photo_share=cfg.photo_share if photos is not None else 0.0)
    cams = list(sample.cameras)
    ids = list(range(len(cams)))
    width = max(len(sample.pairs.get(v, [])) for v in ids)
    sources = np.full((len(ids), max(width, 1)), -1, dtype=np.int64)
    for v in ids:
        srcs = [s for s, _ in sample.pairs.get(v, [])]
        sources[v, : len(srcs)] = srcs
    return CachedScene(
        images=np.asarray(sample.images, dtype=np.uint8),
        K=np.stack([c.K for c in cams]),
        cam_T_world=np.stack([c.cam_T_world for c in cams]),
        depth_range=np.array([[c.depth_min, c.depth_max] for c in cams], dtype=np.float64),
        gt_depths=np.asarray(sample.gt_depths, dtype=np.float32),
        sources=sources,
    )


class SceneCache:
    """Generated scenes by seed, kept as ``.npz`` files so every later epoch costs no rendering.

    With ``photos`` (training scenes of a config with ``photo_share`` > 0) the scenes carry real
    photo textures and are cached under their own names.
    """

    def __init__(self, cfg: TrainConfig, root: str | os.PathLike | None, photos: PhotoBank | None = None) -> None:
        self.cfg = cfg
        self.photos = photos
        self.root = Path(root) if root is not None else None
        if self.root is not None:
            self.root.mkdir(parents=True, exist_ok=True)

    def _path(self, seed: int) -> Path | None:
        if self.root is None:
            return None
        w, h = self.cfg.size
        tag = f"_photo{self.cfg.photo_share:g}" if self.photos is not None else ""
        return self.root / f"{kind_of(self.cfg, seed)}_{w}x{h}_v{self.cfg.scene_views}{tag}_{seed}.npz"

    def get(self, seed: int) -> CachedScene:
        path = self._path(seed)
        if path is not None and path.is_file():
            try:
                with np.load(path) as z:
                    return CachedScene(**{k: z[k] for k in z.files})
            except (OSError, ValueError, KeyError, TypeError):
                path.unlink(missing_ok=True)  # a torn file from an interrupted run: regenerate it
        scene = make_scene(self.cfg, seed, self.photos)
        if path is not None:
            tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp.npz")  # per process: parallel fills never collide
            np.savez(tmp, **scene.__dict__)
            os.replace(tmp, path)
        return scene

    def missing(self, seeds: Sequence[int]) -> list[int]:
        """The seeds whose scene is not on disk yet."""
        return [int(s) for s in seeds if (p := self._path(int(s))) is None or not p.is_file()]

    def prefill(self, seeds: Sequence[int], workers: int) -> int:
        """Generate the scenes of ``seeds`` not on disk yet with ``workers`` processes; returns how many.

        For a fast accelerator, which would otherwise wait for the renderer (about half a CPU-second a scene
        at 160x128): the training then reads every scene from disk. Needs a cache folder.
        """
        require(self.root is not None, ConfigError, "SceneCache.prefill needs a cache folder")
        require(workers >= 1, ConfigError, f"prefill workers must be >= 1, got {workers}")
        todo = self.missing(seeds)
        if not todo:
            return 0
        if workers == 1:
            for seed in todo:
                self.get(seed)
            return len(todo)
        bank = None
        if self.photos is not None:
            bank = self.root / f".photo_bank.{os.getpid()}.npz"
            self.photos.save(bank)
        try:
            ctx = multiprocessing.get_context("spawn")  # no forked CUDA or OpenMP state in the workers
            with ctx.Pool(workers) as pool:
                pool.starmap(_prefill, [(self.cfg.to_dict(), str(self.root), None if bank is None else str(bank),
                                         todo[k::workers]) for k in range(workers)])
        finally:
            if bank is not None:
                bank.unlink(missing_ok=True)
        return len(todo)


def _prefill(cfg: dict, root: str, bank: str | None, seeds: list[int]) -> None:
    """One prefill worker: render ``seeds`` into the cache folder ``root``."""
    torch.set_num_threads(1)
    cache = SceneCache(TrainConfig.from_dict(cfg), root, None if bank is None else PhotoBank.load(bank))
    for seed in seeds:
        cache.get(seed)


@dataclass
class Batch:
    """A training batch.

    Attributes:
        images: (B, N, 3, H, W) uint8, view 0 the reference. src_P_ref: (B, N-1, 4, 4) float32.
        depth_range: (B, 2) float32. gt_depth: (B, H, W) float32. backward: (B,) bool sweep direction.
    """

    images: torch.Tensor
    src_P_ref: torch.Tensor
    depth_range: torch.Tensor
    gt_depth: torch.Tensor
    backward: torch.Tensor


def draw_sample(scene: CachedScene, num_views: int, rng: np.random.Generator, top_sources: int = 4):
    """A reference (one with enough sources and some ground truth) and N-1 of its best sources."""
    V = scene.images.shape[0]
    order = rng.permutation(V)
    for ref in order:
        srcs = [int(s) for s in scene.sources[ref] if s >= 0][: max(top_sources, num_views - 1)]
        if len(srcs) >= num_views - 1 and (scene.gt_depths[ref] > 0).mean() > 0.05:
            chosen = list(rng.choice(srcs, size=num_views - 1, replace=False))
            return int(ref), [int(s) for s in chosen]
    ref = int(order[0])
    others = [v for v in range(V) if v != ref][: num_views - 1]
    return ref, others


def make_batch(scenes: list[CachedScene], cfg: TrainConfig, rng: np.random.Generator, augment: bool = True) -> Batch:
    """Stack one sample of each scene into a batch (``augment``: the config's photometric changes)."""
    images, transforms, ranges, gts, backward = [], [], [], [], []
    for scene in scenes:
        ref, srcs = draw_sample(scene, cfg.num_views, rng)
        views = [ref, *srcs]
        pixels = scene.images[views].copy()
        if augment and cfg.photometric > 0 and rng.random() < cfg.photometric:
            dark = bool(rng.random() < cfg.dark_background)
            pixels = photometric_jitter(pixels, scene.gt_depths[views], rng, dark_background=dark)
        images.append(torch.from_numpy(pixels).permute(0, 3, 1, 2))
        ref_cam = scene.camera(ref)
        transforms.append(torch.stack([
            torch.from_numpy(relative_projection(scene.camera(s), ref_cam)).float() for s in srcs
        ]))
        ranges.append(torch.tensor(scene.depth_range[ref], dtype=torch.float32))
        gts.append(torch.from_numpy(scene.gt_depths[ref].copy()))
        backward.append(bool(cfg.random_sweep and rng.random() < 0.5))
    return Batch(
        images=torch.stack(images),
        src_P_ref=torch.stack(transforms),
        depth_range=torch.stack(ranges),
        gt_depth=torch.stack(gts),
        backward=torch.tensor(backward),
    )
