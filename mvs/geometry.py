"""Projective geometry on tensors: pixel grids, back-projection, projection and plane-sweep warping.

Convention: integer pixel coordinates ``(u, v)`` are pixel centres, ``u`` the column, ``v`` the row.
A pixel ``(u, v)`` with depth ``d`` in a camera with intrinsics ``K`` and transform ``cam_T_world`` is the
world point ``world_T_cam @ [d * K^-1 (u, v, 1), 1]``. ``pixel_P_world`` is the 4x4 matrix whose first
three rows are ``K @ cam_T_world[:3]`` and last row ``[0, 0, 0, 1]``; ``src_P_ref`` maps reference
"pixel-depth" coordinates ``(u d, v d, d, 1)`` to source ones.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from mvs.check import check_shape, check_shapes
from mvs.io.cams import Camera


def relative_projection(src: Camera, ref: Camera) -> np.ndarray:
    """(4, 4) float64 ``src_P_ref = src_P_world @ inv(ref_P_world)``."""
    return src.projection() @ np.linalg.inv(ref.projection())


def pixel_grid(height: int, width: int, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32):
    """Homogeneous pixel centres.

    Returns:
        (3, H*W) tensor of ``(u, v, 1)`` in row-major order (``v`` outer, ``u`` inner).
    """
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype),
        torch.arange(width, device=device, dtype=dtype),
        indexing="ij",
    )
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones_like(u).reshape(-1)], dim=0)


def backproject(depth: torch.Tensor, K: torch.Tensor, world_T_cam: torch.Tensor) -> torch.Tensor:
    """Lift depth maps to world points.

    Args:
        depth: (B, H, W) metric z-depth.
        K: (B, 3, 3) intrinsics.
        world_T_cam: (B, 4, 4) camera -> world.

    Returns:
        (B, 3, H, W) world points.
    """
    sizes = check_shapes([(depth, "B H W", "depth"), (K, "B 3 3", "K"), (world_T_cam, "B 4 4", "world_T_cam")])
    B, H, W = sizes["B"], sizes["H"], sizes["W"]
    grid = pixel_grid(H, W, depth.device, depth.dtype)
    rays = torch.linalg.inv(K) @ grid  # (B, 3, HW)
    cam_pts = rays * depth.reshape(B, 1, H * W)
    world = world_T_cam[:, :3, :3] @ cam_pts + world_T_cam[:, :3, 3:4]
    return world.reshape(B, 3, H, W)


def project(points: torch.Tensor, pixel_P_world: torch.Tensor, eps: float = 1e-8) -> tuple[torch.Tensor, torch.Tensor]:
    """Project world points into a camera.

    Args:
        points: (B, 3, N) world points.
        pixel_P_world: (B, 4, 4) projection.

    Returns:
        uv: (B, 2, N) pixel coordinates; z: (B, N) depth (points behind the camera have z <= 0).
    """
    check_shapes([(points, "B 3 N", "points"), (pixel_P_world, "B 4 4", "pixel_P_world")])
    xyz = pixel_P_world[:, :3, :3] @ points + pixel_P_world[:, :3, 3:4]
    z = xyz[:, 2]
    uv = xyz[:, :2] / z.unsqueeze(1).clamp(min=eps)
    return uv, z


def normalise_uv(uv: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Pixel coordinates -> grid_sample coordinates for ``align_corners=True``.

    Args:
        uv: (..., 2) pixel coordinates.

    Returns:
        (..., 2) in [-1, 1] over the pixel centres (outside for pixels off the image).
    """
    scale = uv.new_tensor([2.0 / max(width - 1, 1), 2.0 / max(height - 1, 1)])
    return uv * scale - 1.0


def sample_bilinear(image: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinearly sample an image at pixel coordinates, zero outside.

    Args:
        image: (B, C, H, W).
        uv: (B, Ho, Wo, 2) pixel coordinates into ``image``.

    Returns:
        (B, C, Ho, Wo).
    """
    sizes = check_shape(image, "B C H W", "image")
    check_shape(uv, "B * * 2", "uv", {"B": sizes["B"]})
    grid = normalise_uv(uv, sizes["H"], sizes["W"])
    return F.grid_sample(image, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


def warp_to_reference(
    src_feat: torch.Tensor, src_P_ref: torch.Tensor, depth: torch.Tensor, ref_size: tuple[int, int]
) -> torch.Tensor:
    """Plane-sweep warping: source features seen from the reference at fronto-parallel depth planes.

    Args:
        src_feat: (B, C, Hs, Ws) source feature map.
        src_P_ref: (B, 4, 4) reference pixel-depth coordinates -> source ones (see module docstring).
        depth: (B, D) metric depths of the planes.
        ref_size: (H, W) of the reference.

    Returns:
        (B, C, D, H, W) warped features; zero where the plane projects outside the source.
    """
    sizes = check_shapes(
        [(src_feat, "B C Hs Ws", "src_feat"), (src_P_ref, "B 4 4", "src_P_ref"), (depth, "B D", "depth")]
    )
    B, C, D = sizes["B"], sizes["C"], sizes["D"]
    H, W = ref_size
    grid = pixel_grid(H, W, src_feat.device, src_P_ref.dtype)  # (3, HW)
    rot = src_P_ref[:, :3, :3] @ grid  # (B, 3, HW)
    xyz = rot.unsqueeze(2) * depth.to(rot.dtype).view(B, 1, D, 1) + src_P_ref[:, :3, 3].view(B, 3, 1, 1)
    z = xyz[:, 2:3]
    # Points behind the source camera are sent far outside the image so they sample zeros.
    valid = z > 1e-6
    uv = torch.where(valid, xyz[:, :2] / z.clamp(min=1e-6), torch.full_like(xyz[:, :2], -1e6))
    uv = uv.permute(0, 2, 3, 1).reshape(B, D * H, W, 2)
    grid_n = normalise_uv(uv, src_feat.shape[-2], src_feat.shape[-1]).to(src_feat.dtype)
    warped = F.grid_sample(src_feat, grid_n, mode="bilinear", padding_mode="zeros", align_corners=True)
    return warped.view(B, C, D, H, W)


def inverse_depth_hypotheses(depth_min: torch.Tensor, depth_max: torch.Tensor, num_depth: int) -> torch.Tensor:
    """Depth planes uniform in inverse depth, from near to far.

    Args:
        depth_min: (B,) nearest depth.
        depth_max: (B,) farthest depth.

    Returns:
        (B, D) depths, ``1 / linspace(1/d_min, 1/d_max, D)``.
    """
    check_shapes([(depth_min, "B", "depth_min"), (depth_max, "B", "depth_max")])
    t = torch.linspace(0.0, 1.0, num_depth, device=depth_min.device, dtype=torch.float64)
    inv = (1.0 / depth_min.double()).unsqueeze(1) * (1 - t) + (1.0 / depth_max.double()).unsqueeze(1) * t
    return (1.0 / inv).to(depth_min.dtype)
