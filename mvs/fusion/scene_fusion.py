"""Fusion of a folder of depth maps for a scene: read the maps, fuse, write ``points.ply``.

Layout read from ``depth_dir`` (what :func:`mvs.pipeline.reconstruct` writes, or another method's output)::

    depths/{id:08d}.pfm          depth map of view id (required for a view to take part)
    confidence/{id:08d}.pfm      its confidence in [0, 1] (absent: 1.0 everywhere, e.g. ground truth)
    cams/{id:08d}_cam.txt        its camera at the depth map's resolution (absent: the scene's camera
                                 scaled to the depth map's size)

Views without a depth map are left out, and left out of every other view's sources as well. Colours come
from the scene's images resized to the depth maps' resolution (Lanczos, as :func:`mvs.scene.prepare_view`).

Memory: the depth maps of all views stay in memory (4 bytes per pixel per view) because every view is a
source of others; confidence maps and images are loaded for one reference view at a time.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from mvs.errors import SceneError
from mvs.fusion.dynamic import FusionParams
from mvs.fusion.fuse import ViewFusionStats, fuse_views
from mvs.io.images import read_image
from mvs.io.layout import POINTS_FILE, depth_camera, view_files
from mvs.io.pfm import read_pfm
from mvs.io.ply import write_ply
from mvs.scene import Scene


@dataclass(frozen=True)
class FusionReport:
    """What :func:`fuse_depth_dir` did.

    Attributes:
        views: view id -> its statistics (kept share, mean confidence, seconds, ...), for the fused views.
        missing: ids of scene views without a depth map (left out).
        points: points written to the PLY file (after voxel averaging).
        seconds: wall time of the whole fusion, reading and writing included.
        ply_path: the written point cloud.
        params: the settings used.
    """

    views: dict[int, ViewFusionStats]
    missing: list[int]
    points: int
    seconds: float
    ply_path: Path
    params: FusionParams


def _read_map(path: Path, what: str) -> np.ndarray:
    """A one-channel PFM as (H, W) float32; SceneError naming the file otherwise."""
    data = read_pfm(path)
    if data.ndim != 2:
        raise SceneError(f"{path}: {what} must be a one-channel PFM (Pf), got shape {data.shape}")
    return data


class _Lazy(Sequence):
    """A sequence whose item ``k`` is ``load(ids[k])``, loaded when accessed (so one view at a time)."""

    def __init__(self, ids: list[int], load: Callable[[int], np.ndarray]) -> None:
        self.ids, self.load = ids, load

    def __len__(self) -> int:
        return len(self.ids)

    def __getitem__(self, k: int) -> np.ndarray:
        return self.load(self.ids[k])


def _image_at(scene: Scene, size: tuple[int, int], view_id: int) -> np.ndarray:
    """(H, W, 3) uint8 image of a view resized to ``size`` = (H, W)."""
    image = read_image(scene.view(view_id).image_path)
    if image.shape[:2] == size:
        return image
    resized = Image.fromarray(image).resize((size[1], size[0]), resample=Image.Resampling.LANCZOS)
    return np.asarray(resized, dtype=np.uint8)


def _confidence(depth_dir: Path, size: tuple[int, int], view_id: int) -> np.ndarray:
    """(H, W) float32 confidence map of a view; 1.0 everywhere when it has none."""
    path = view_files(depth_dir, view_id)[1]
    if not path.is_file():
        return np.ones(size, dtype=np.float32)
    conf = _read_map(path, "confidence map")
    if conf.shape != size:
        raise SceneError(
            f"{path}: confidence map is {conf.shape[1]}x{conf.shape[0]}, its depth map is "
            f"{size[1]}x{size[0]}; they must match"
        )
    return conf


def fuse_depth_dir(scene: Scene, depth_dir: str | Path, out_dir: str | Path, params: FusionParams) -> FusionReport:
    """Fuse the depth maps of ``depth_dir`` into ``out_dir/points.ply``.

    Args:
        scene: the scene the depth maps belong to (images for colours, cameras, pair list).
        depth_dir: folder with ``depths/``, optional ``confidence/`` and ``cams/`` (see the module docstring).
        out_dir: where ``points.ply`` is written (created if needed; may be ``depth_dir``).
        params: fusion settings.

    Returns:
        The report: per-view statistics, missing views, points written, seconds.

    Raises:
        SceneError: no depth map at all, unreadable maps, or depth maps of different sizes.
    """
    start = time.perf_counter()
    depth_dir, out_dir = Path(depth_dir), Path(out_dir)
    ids = [v for v in scene.view_ids if view_files(depth_dir, v)[0].is_file()]
    missing = sorted(set(scene.view_ids) - set(ids))
    if not ids:
        raise SceneError(
            f"{depth_dir / 'depths'}: no depth map of any scene view (expected files named {{id:08d}}.pfm "
            f"for views {scene.view_ids[:10]})"
        )
    maps = {v: _read_map(view_files(depth_dir, v)[0], "depth map") for v in ids}
    size = maps[ids[0]].shape
    for v in ids:
        if maps[v].shape != size:
            raise SceneError(
                f"{view_files(depth_dir, v)[0]}: depth map is {maps[v].shape[1]}x{maps[v].shape[0]}, but "
                f"{view_files(depth_dir, ids[0])[0]} is {size[1]}x{size[0]}; fusion needs one size for all"
            )
    depths = torch.from_numpy(np.stack([maps[v] for v in ids]))
    del maps
    position = {v: k for k, v in enumerate(ids)}
    cameras = [depth_camera(scene, depth_dir, v, size) for v in ids]
    pairs = [[position[s] for s in scene.view(v).source_ids if s in position] for v in ids]

    confs = _Lazy(ids, partial(_confidence, depth_dir, size))
    images = _Lazy(ids, partial(_image_at, scene, size))
    cloud = fuse_views(depths, confs, cameras, images, pairs, params)
    out_dir.mkdir(parents=True, exist_ok=True)
    ply_path = out_dir / POINTS_FILE
    write_ply(ply_path, cloud.points, cloud.colours, cloud.normals)
    return FusionReport(
        views={ids[s.index]: s for s in cloud.views},
        missing=missing,
        points=len(cloud),
        seconds=time.perf_counter() - start,
        ply_path=ply_path,
        params=params,
    )
