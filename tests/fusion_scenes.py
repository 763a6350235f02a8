"""Analytic test scenes for fusion: a sphere resting above a ground plane, seen by a ring of cameras.

Depth maps are exact ray casts (no rendering), so fused points can be compared with the true surfaces.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scene_factory import write_scene

from mvs.io.cams import Camera
from mvs.io.pfm import write_pfm
from mvs.io.ply import write_ply
from mvs.synth.cameras import look_at

SPHERE_RADIUS = 1.0
PLANE_Z = -1.0
PLANE_HALF = 2.5


def ring_cameras(views: int, width: int, height: int, radius: float = 4.0, elevation: float = 2.0) -> list[Camera]:
    """``views`` cameras on a ring around the z axis, all looking at the origin."""
    f = 1.1 * width
    K = np.array([[f, 0, width / 2 - 0.5], [0, f, height / 2 - 0.5], [0, 0, 1.0]])
    cams = []
    for i in range(views):
        a = 2 * np.pi * i / views
        eye = np.array([radius * np.cos(a), radius * np.sin(a), elevation])
        cams.append(Camera(K=K.copy(), cam_T_world=look_at(eye, np.zeros(3)), depth_min=1.0, depth_max=9.0))
    return cams


def cast(cam: Camera, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Exact z-depth of the sphere + square plane scene along the rays of pixels (u, v) (any shape); inf: miss."""
    rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(cam.K).T  # camera rays with z = 1
    d = rays @ cam.world_T_cam[:3, :3].T  # world directions, scaled so that t is the z-depth
    c = cam.center
    # Sphere |c + t d| = r.
    a = np.einsum("...k,...k->...", d, d)
    b = d @ c
    disc = b * b - a * (c @ c - SPHERE_RADIUS**2)
    t_sphere = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
    t_sphere = np.where(t_sphere > 0, t_sphere, np.inf)
    # Plane z = PLANE_Z, |x|, |y| <= PLANE_HALF.
    with np.errstate(divide="ignore", invalid="ignore"):
        t_plane = (PLANE_Z - c[2]) / d[..., 2]
    hit = c + t_plane[..., None] * d
    on_plane = (t_plane > 0) & (np.abs(hit[..., 0]) <= PLANE_HALF) & (np.abs(hit[..., 1]) <= PLANE_HALF)
    return np.minimum(t_sphere, np.where(on_plane, t_plane, np.inf))


def ray_cast(cam: Camera, width: int, height: int) -> np.ndarray:
    """(H, W) float32 z-depth map of the scene; 0 where a ray hits nothing."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    t = cast(cam, u, v)
    return np.where(np.isfinite(t), t, 0.0).astype(np.float32)


def visible(points: np.ndarray, cam: Camera, width: int, height: int) -> np.ndarray:
    """(M,) bool: which of (M, 3) surface points a view sees (inside its image, not occluded); exact."""
    P = cam.projection()
    uvz = points @ P[:3, :3].T + P[:3, 3]
    z = uvz[:, 2]
    u, v = uvz[:, 0] / z, uvz[:, 1] / z
    inside = (z > 0) & (u >= -0.5) & (u <= width - 0.5) & (v >= -0.5) & (v <= height - 0.5)
    return inside & (np.abs(cast(cam, u, v) - z) < 1e-6 * z)


def ring_pairs(views: int, num_src: int) -> list[list[int]]:
    """Each view's nearest neighbours on the ring, nearest first."""
    pairs = []
    for ref in range(views):
        others = sorted(
            (v for v in range(views) if v != ref), key=lambda v: (min((v - ref) % views, (ref - v) % views), v)
        )
        pairs.append(others[:num_src])
    return pairs


def surface_samples(spacing: float) -> np.ndarray:
    """(N, 3) points on the sphere and the plane, about ``spacing`` apart (the ground-truth cloud)."""
    n_sphere = int(4 * np.pi * SPHERE_RADIUS**2 / spacing**2)
    k = np.arange(n_sphere) + 0.5
    polar = np.arccos(1 - 2 * k / n_sphere)
    azimuth = np.pi * (1 + 5**0.5) * k
    sphere = SPHERE_RADIUS * np.stack(
        [np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)], axis=1
    )
    g = np.arange(-PLANE_HALF, PLANE_HALF + 1e-9, spacing)
    gx, gy = np.meshgrid(g, g)
    plane = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, PLANE_Z)], axis=1)
    plane = plane[np.linalg.norm(plane[:, :2], axis=1) > 0]  # under the sphere's lowest point is hidden anyway
    return np.concatenate([sphere, plane]).astype(np.float32)


@dataclass
class TensorScene:
    """Everything :func:`mvs.fusion.fuse_views` takes, for a ring scene."""

    depths: torch.Tensor  # (V, H, W)
    cameras: list[Camera]
    images: torch.Tensor  # (V, H, W, 3) uint8
    pairs: list[list[int]]


def ring_scene(views: int, width: int, height: int, num_src: int = 10, seed: int = 0) -> TensorScene:
    """Exact depth maps of the ring scene with random colour images."""
    cams = ring_cameras(views, width, height)
    depths = torch.from_numpy(np.stack([ray_cast(c, width, height) for c in cams]))
    rng = np.random.default_rng(seed)
    images = torch.from_numpy(rng.integers(0, 256, size=(views, height, width, 3), dtype=np.uint8))
    return TensorScene(depths=depths, cameras=cams, images=images, pairs=ring_pairs(views, num_src))


def write_ring_scene(
    root: Path, views: int, width: int, height: int, num_src: int = 10, gt_spacing: float = 0.02
) -> TensorScene:
    """Write the ring scene in the MVSNet layout with ``gt_depths/`` and ``gt_points.ply``.

    Also writes the exact depth maps as ``root/gt_fused_input/depths/`` (no confidence, no cams), ready for
    :func:`mvs.fusion.fuse_depth_dir`. Returns the scene as tensors (images as written).
    """
    scene = ring_scene(views, width, height, num_src)
    written = write_scene(
        root,
        num_views=views,
        size=(width, height),
        cameras=dict(enumerate(scene.cameras)),
        pairs={ref: [(src, 1.0 / (1 + k)) for k, src in enumerate(srcs)] for ref, srcs in enumerate(scene.pairs)},
    )
    images = torch.from_numpy(np.stack([written.images[v] for v in range(views)]))
    for folder in (root / "gt_depths", root / "gt_fused_input" / "depths"):
        folder.mkdir(parents=True, exist_ok=True)
        for v in range(views):
            write_pfm(folder / f"{v:08d}.pfm", scene.depths[v].numpy())
    gt = surface_samples(gt_spacing)
    write_ply(root / "gt_points.ply", gt, np.zeros_like(gt, dtype=np.uint8))
    return TensorScene(depths=scene.depths, cameras=scene.cameras, images=images, pairs=scene.pairs)
