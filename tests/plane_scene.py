"""Analytic test scenes: a randomly textured plane seen by a few pinhole cameras.

The world frame is the reference camera's frame. The plane ``n . X = c`` carries a texture defined in a
wide "texture camera" placed at the reference centre; each view is rendered exactly by intersecting its
pixel rays with the plane and sampling the texture there, so the ground-truth depth is known in closed form.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from mvs.geometry import pixel_grid, sample_bilinear
from mvs.io.cams import Camera, write_cam
from mvs.io.images import write_png
from mvs.io.pair import write_pair
from mvs.io.pfm import write_pfm


def intrinsics(width: int, height: int, focal: float) -> np.ndarray:
    """(3, 3) K with the principal point at the image centre."""
    return np.array([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]])


def rotation_y(degrees: float) -> np.ndarray:
    """(3, 3) rotation about the camera's y axis."""
    a = np.deg2rad(degrees)
    return np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])


def camera_at(
    centre: tuple[float, float, float],
    K: np.ndarray,
    depth_range: tuple[float, float],
    yaw_degrees: float = 0.0,
) -> Camera:
    """A camera with centre ``centre`` (world), rotated by ``yaw_degrees`` about y, looking along +z."""
    cam_R_world = rotation_y(yaw_degrees)
    cam_T_world = np.eye(4)
    cam_T_world[:3, :3] = cam_R_world
    cam_T_world[:3, 3] = -cam_R_world @ np.asarray(centre, dtype=np.float64)
    return Camera(K=K, cam_T_world=cam_T_world, depth_min=depth_range[0], depth_max=depth_range[1])


def texture(height: int, width: int, seed: int) -> torch.Tensor:
    """(1, 1, H, W) smooth random texture in [0, 1]: noise on a grid of 2 px cells, bilinearly upsampled."""
    gen = torch.Generator().manual_seed(seed)
    coarse = torch.rand(1, 1, height // 2 + 1, width // 2 + 1, generator=gen, dtype=torch.float64)
    fine = F.interpolate(coarse, scale_factor=2, mode="bilinear", align_corners=False)
    return fine[..., :height, :width].contiguous()


def plane_depth(cam: Camera, size: tuple[int, int], normal: np.ndarray, offset: float) -> np.ndarray:
    """(H, W) z-depth in ``cam`` of the plane ``normal . X = offset`` (world) for an image of ``size`` (W, H)."""
    width, height = size
    rays_cam = np.linalg.inv(cam.K) @ pixel_grid(height, width, dtype=torch.float64).numpy()  # (3, HW), z = 1
    world_R_cam = cam.world_T_cam[:3, :3]
    rays_world = world_R_cam @ rays_cam
    centre = cam.center
    scale = (offset - normal @ centre) / (normal @ rays_world)  # ray parameter = z-depth since ray z = 1
    return scale.reshape(height, width)


def render(
    cam: Camera, size: tuple[int, int], tex: torch.Tensor, tex_cam: Camera, normal: np.ndarray, offset: float
) -> np.ndarray:
    """(H, W, 3) uint8 view of ``size`` (W, H) of the textured plane from ``cam``."""
    depth = plane_depth(cam, size, normal, offset)
    height, width = depth.shape
    rays_cam = np.linalg.inv(cam.K) @ pixel_grid(height, width, dtype=torch.float64).numpy()
    points_cam = rays_cam * depth.reshape(1, -1)
    points_world = cam.world_T_cam[:3, :3] @ points_cam + cam.world_T_cam[:3, 3:4]
    tex_xyz = tex_cam.K @ (tex_cam.cam_T_world[:3, :3] @ points_world + tex_cam.cam_T_world[:3, 3:4])
    uv = (tex_xyz[:2] / tex_xyz[2:]).T.reshape(1, height, width, 2)
    gray = sample_bilinear(tex, torch.from_numpy(uv))[0, 0].numpy()
    rgb = np.stack([gray, 0.9 * gray + 0.05, 0.8 * gray + 0.1], axis=-1)
    return np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)


def plane_views(
    centres: list[tuple[float, float, float]],
    yaws: list[float] | None = None,
    size: tuple[int, int] = (64, 48),
    focal: float = 60.0,
    normal: tuple[float, float, float] = (0.0, 0.0, 1.0),
    offset: float = 2.0,
    depth_range: tuple[float, float] = (1.0, 4.0),
    seed: int = 0,
) -> tuple[list[np.ndarray], list[Camera], np.ndarray]:
    """Views of a textured plane; view 0 is the reference at the world origin.

    Args:
        centres: camera centres (world); the first should be (0, 0, 0).
        yaws: rotation of each camera about y in degrees (default 0).
        size: (W, H) of every image.
        normal, offset: the plane ``normal . X = offset``.

    Returns:
        images (H, W, 3) uint8, cameras, and the (H, W) ground-truth depth of view 0.
    """
    width, height = size
    K = intrinsics(width, height, focal)
    yaws = yaws if yaws is not None else [0.0] * len(centres)
    cams = [camera_at(c, K, depth_range, yaw) for c, yaw in zip(centres, yaws, strict=True)]
    tex_size = (4 * width, 4 * height)
    tex_cam = camera_at((0.0, 0.0, 0.0), intrinsics(*tex_size, focal), depth_range)
    tex = texture(tex_size[1], tex_size[0], seed)
    n = np.asarray(normal, dtype=np.float64)
    images = [render(cam, size, tex, tex_cam, n, offset) for cam in cams]
    return images, cams, plane_depth(cams[0], size, n, offset).astype(np.float32)


def write_plane_scene(
    root: Path,
    seed: int = 0,
    gt_scale: int = 1,
    offset: float = 2.0,
    normal: tuple[float, float, float] = (0.0, 0.0, 1.0),
) -> Path:
    """A three-view 64x48 MVSNet scene of a textured plane with ``gt_depths/`` for every view.

    Args:
        root: the scene folder to create.
        gt_scale: the ground-truth depth maps are this many times larger than the images (resampling them to
            the images' resolution must still line up).
        normal, offset: the plane ``normal . X = offset`` (default: fronto-parallel at depth 2).
    """
    size = (64, 48)
    centres = [(0.0, 0.0, 0.0), (-0.2, 0.0, 0.0), (0.2, 0.02, 0.0)]
    images, cams, _ = plane_views(centres, size=size, normal=normal, offset=offset, seed=seed)
    for sub in ("images", "cams", "gt_depths"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    n = np.asarray(normal, dtype=np.float64)
    for view_id, (image, cam) in enumerate(zip(images, cams, strict=True)):
        write_png(root / "images" / f"{view_id:08d}.png", image)
        write_cam(root / "cams" / f"{view_id:08d}_cam.txt", cam)
        gt_size = (size[0] * gt_scale, size[1] * gt_scale)
        gt = plane_depth(cam.scaled(gt_scale, gt_scale), gt_size, n, offset).astype(np.float32)
        write_pfm(root / "gt_depths" / f"{view_id:08d}.pfm", gt)
    write_pair(root / "pair.txt", {v: [(s, 1.0) for s in range(len(images)) if s != v] for v in range(len(images))})
    return root
