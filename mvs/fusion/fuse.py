"""Depth-map fusion on tensors: filter every reference view against its source views, average, lift to 3D.

Memory stays bounded for any number of views and image size: reference views are processed one at a time,
only that view's source maps are moved to the compute device, and its valid pixels are checked in chunks of
``FusionParams.pixel_chunk`` (peak memory O(pixel_chunk * num_src + num_src * H * W)). There is no per-pixel
Python loop: each chunk is one batched forward-backward reprojection against all its sources.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from mvs.check import check_shape, require
from mvs.device import resolve_device
from mvs.errors import SceneError, ShapeError
from mvs.fusion.cloud import oriented_normals, voxel_downsample
from mvs.fusion.consistency import reprojection_errors, source_stack
from mvs.fusion.dynamic import FusionParams, select_pixels
from mvs.geometry import backproject, relative_projection
from mvs.io.cams import Camera


@dataclass(frozen=True)
class ViewFusionStats:
    """What fusion did with one reference view.

    Attributes:
        index: position of the view in the inputs of :func:`fuse_views`.
        pixels: pixels of its depth map (H * W).
        valid: pixels with a depth (> 0, finite).
        kept: pixels that passed the filter and became points (before voxel averaging).
        mean_confidence: mean confidence over the valid pixels (0 when there are none).
        sources: source views actually used for the check.
        seconds: wall time spent on this view.
    """

    index: int
    pixels: int
    valid: int
    kept: int
    mean_confidence: float
    sources: int
    seconds: float

    @property
    def kept_share(self) -> float:
        """Share of the depth map's pixels kept, in [0, 1]."""
        return self.kept / self.pixels if self.pixels else 0.0


@dataclass(frozen=True)
class FusedCloud:
    """A fused, coloured point cloud.

    Attributes:
        points: (N, 3) float32 world points.
        colours: (N, 3) uint8 RGB, from the reference image of each point.
        view_index: (N,) int32 position (in the inputs) of the reference view each point came from.
        normals: (N, 3) float32 unit normals facing a camera that saw the point, or None.
        views: per input view, what fusion did with it.
    """

    points: np.ndarray
    colours: np.ndarray
    view_index: np.ndarray
    normals: np.ndarray | None
    views: tuple[ViewFusionStats, ...]

    def __len__(self) -> int:
        return int(self.points.shape[0])


def _check_pairs(pairs: Sequence[Sequence[int]], num_views: int) -> None:
    require(
        len(pairs) == num_views,
        SceneError,
        f"pairs: expected one source list per view ({num_views}), got {len(pairs)}",
    )
    for ref, sources in enumerate(pairs):
        for src in sources:
            require(
                0 <= src < num_views and src != ref,
                SceneError,
                f"pairs[{ref}]: source {src} is not another view (expected 0 <= src < {num_views}, src != {ref})",
            )


ViewMaps = torch.Tensor | np.ndarray | Sequence[torch.Tensor | np.ndarray]
"""Per-view maps: one (V, ...) tensor, or any sequence whose item ``v`` is view v's map (loaded on access)."""


def _fuse_reference(
    ref: int,
    depths: torch.Tensor,
    conf: torch.Tensor,
    cameras: Sequence[Camera],
    sources: Sequence[int],
    params: FusionParams,
    device: torch.device,
) -> tuple[torch.Tensor, torch.Tensor, int, float]:
    """Filter one reference view.

    Args:
        ref: position of the reference view.
        depths: (V, H, W) all depth maps (only the reference's and its sources' are used).
        conf: (H, W) the reference's confidence.

    Returns:
        kept (K,) flat pixel indices, their fused depths (K,), the number of valid pixels, their mean confidence.
    """
    width = depths.shape[2]
    depth = depths[ref].reshape(-1).to(device)
    conf = conf.reshape(-1).to(device)
    pixels = torch.nonzero(torch.isfinite(depth) & (depth > 0)).squeeze(1)
    valid = int(pixels.numel())
    mean_conf = float(conf[pixels].double().mean()) if valid else 0.0
    if not sources or not valid:
        empty = torch.zeros(0, dtype=torch.long, device=device)
        return empty, torch.zeros(0, dtype=depth.dtype, device=device), valid, mean_conf

    stack = source_stack(depths[list(sources)].to(device))
    src_P_ref = torch.from_numpy(np.stack([relative_projection(cameras[s], cameras[ref]) for s in sources]))
    ref_P_src = torch.from_numpy(np.stack([relative_projection(cameras[ref], cameras[s]) for s in sources]))
    src_P_ref, ref_P_src = src_P_ref.to(device, depth.dtype), ref_P_src.to(device, depth.dtype)

    kept_pixels, kept_depths = [], []
    for chunk in pixels.split(params.pixel_chunk):
        uv = torch.stack([chunk % width, torch.div(chunk, width, rounding_mode="floor")], dim=1).to(depth.dtype)
        d = depth[chunk]
        psi, phi, depth_reproj = reprojection_errors(uv, d, stack, src_P_ref, ref_P_src)
        keep, used = select_pixels(psi, phi, conf[chunk], params)
        fused = (d + (depth_reproj * used).sum(dim=1)) / (1 + used.sum(dim=1))
        kept_pixels.append(chunk[keep])
        kept_depths.append(fused[keep])
    return torch.cat(kept_pixels), torch.cat(kept_depths), valid, mean_conf


def world_points(cam: Camera, pixels: torch.Tensor, depth: torch.Tensor, size: tuple[int, int]) -> np.ndarray:
    """World points of chosen pixels of one view at given depths.

    Args:
        cam: the view's camera (K at the depth map's resolution).
        pixels: (K,) flat pixel indices (``v * W + u``) of an image of ``size`` (H, W).
        depth: (K,) their metric depths.

    Returns:
        (K, 3) float32 world points (back-projected in float64: scenes far from the origin keep their precision).
    """
    depth_map = torch.zeros(size[0] * size[1], dtype=torch.float64)
    depth_map[pixels] = depth.double()
    world = backproject(
        depth_map.view(1, *size),
        torch.from_numpy(cam.K).unsqueeze(0),
        torch.from_numpy(cam.world_T_cam).unsqueeze(0),
    )  # (1, 3, H, W); float64 so that scenes far from the world origin keep their precision
    return world.reshape(3, -1)[:, pixels].t().float().numpy()


def fuse_views(
    depths: torch.Tensor,
    confs: ViewMaps | None,
    cameras: Sequence[Camera],
    images: ViewMaps,
    pairs: Sequence[Sequence[int]],
    params: FusionParams,
) -> FusedCloud:
    """Fuse V depth maps into one coloured point cloud (paper §3.5).

    Args:
        depths: (V, H, W) metric depth maps; <= 0 or non-finite marks pixels without a depth.
        confs: (V, H, W) confidence (probability of the selected depth) in [0, 1], or a sequence of V (H, W)
            maps, or None for all ones (ground truth).
        cameras: V cameras at the depth maps' resolution.
        images: (V, H, W, 3) uint8 RGB at the depth maps' resolution (the points' colours), or a sequence of
            V (H, W, 3) images. A sequence is read one item at a time, so lazy loading bounds memory.
        pairs: for each view, the positions of its source views, best first; the first
            ``params.num_src`` are used.
        params: fusion settings.

    Returns:
        The fused cloud and per-view statistics.

    Raises:
        ShapeError: inputs of inconsistent shapes.
        SceneError: a pair list naming a view that does not exist or the view itself.
        ConfigError: a bad device or voxel size.
    """
    sizes = check_shape(depths, "V H W", "depths")
    num_views, size = sizes["V"], (sizes["H"], sizes["W"])
    for name, maps in (("confs", confs), ("images", images)):
        require(
            maps is None or len(maps) == num_views,
            ShapeError,
            f"{name}: expected {num_views} views like depths, got {0 if maps is None else len(maps)}",
        )
    require(len(cameras) == num_views, SceneError, f"cameras: expected {num_views}, got {len(cameras)}")
    _check_pairs(pairs, num_views)
    device = resolve_device(params.device, "fusion device")
    depths = depths.float()

    points, colours, view_index, stats = [], [], [], []
    for ref in range(num_views):
        start = time.perf_counter()
        image = np.asarray(images[ref])
        check_shape(image, "H W 3", f"images[{ref}]", dict(sizes))
        if confs is None:
            conf = torch.ones(size)
        else:
            conf = torch.as_tensor(confs[ref]).float()
            check_shape(conf, "H W", f"confs[{ref}]", dict(sizes))
        sources = list(pairs[ref])[: params.num_src]
        kept, fused, valid, mean_conf = _fuse_reference(ref, depths, conf, cameras, sources, params, device)
        kept = kept.cpu()
        points.append(world_points(cameras[ref], kept, fused.cpu(), size))
        colours.append(image.reshape(-1, 3)[kept.numpy()].astype(np.uint8))
        view_index.append(np.full(len(kept), ref, dtype=np.int32))
        stats.append(
            ViewFusionStats(
                index=ref,
                pixels=size[0] * size[1],
                valid=valid,
                kept=int(len(kept)),
                mean_confidence=mean_conf,
                sources=len(sources),
                seconds=time.perf_counter() - start,
            )
        )

    all_points = np.concatenate(points) if points else np.zeros((0, 3), np.float32)
    all_colours = np.concatenate(colours) if colours else np.zeros((0, 3), np.uint8)
    all_views = np.concatenate(view_index) if view_index else np.zeros(0, np.int32)
    if params.voxel_size is not None:
        all_points, all_colours, all_views = voxel_downsample(all_points, all_colours, all_views, params.voxel_size)
    normals = None
    if params.normals:
        centres = np.stack([cam.center for cam in cameras])
        normals = oriented_normals(all_points, centres[all_views], params.normals_knn)
    return FusedCloud(points=all_points, colours=all_colours, view_index=all_views, normals=normals, views=tuple(stats))
