"""Point-cloud post-processing after fusion: voxel averaging and oriented normals."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import torch

from mvs.check import check_shapes, require
from mvs.errors import ConfigError

# Voxel indices are packed into one int64 key; 2**20 voxels per axis keeps the product below 2**62.
_MAX_VOXELS_PER_AXIS = 1 << 20


def voxel_downsample(
    points: np.ndarray, colours: np.ndarray, view_ids: np.ndarray, voxel_size: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Average the points and colours falling into each cubic voxel.

    Convention: voxels are aligned with the cloud's minimum corner; a voxel's point is the mean of its
    members (so the output is not snapped to a grid), its colour the rounded mean colour and its view id
    that of its first member (used later to orient normals towards a camera that saw the surface).

    Args:
        points: (N, 3) float world points.
        colours: (N, 3) uint8 RGB.
        view_ids: (N,) integer id of the view each point came from.
        voxel_size: voxel edge in scene units, > 0.

    Returns:
        points (M, 3) float32, colours (M, 3) uint8, view_ids (M,) int32, with M <= N.

    Raises:
        ConfigError: the voxel is so small that the grid would need more than 2**20 voxels per axis.
    """
    check_shapes([(points, "N 3", "points"), (colours, "N 3", "colours"), (view_ids, "N", "view_ids")])
    require(voxel_size > 0, ConfigError, f"voxel_size must be > 0, got {voxel_size}")
    if len(points) == 0:
        return points.astype(np.float32), colours.astype(np.uint8), view_ids.astype(np.int32)
    pts = torch.from_numpy(np.ascontiguousarray(points, dtype=np.float64))
    ijk = torch.floor((pts - pts.min(dim=0).values) / voxel_size).long()
    extent = ijk.max(dim=0).values + 1
    require(
        bool((extent <= _MAX_VOXELS_PER_AXIS).all()),
        ConfigError,
        f"voxel_size {voxel_size} is too small for a cloud spanning {extent.tolist()} voxels per axis "
        f"(at most {_MAX_VOXELS_PER_AXIS}); choose a larger voxel",
    )
    key = (ijk[:, 0] * extent[1] + ijk[:, 1]) * extent[2] + ijk[:, 2]
    _, inverse, counts = torch.unique(key, return_inverse=True, return_counts=True)
    m = len(counts)
    sums = torch.zeros(m, 3, dtype=torch.float64).index_add_(0, inverse, pts)
    col = torch.zeros(m, 3, dtype=torch.float64).index_add_(0, inverse, torch.from_numpy(colours).double())
    order = torch.arange(len(key))
    first = torch.full((m,), len(key), dtype=torch.long).scatter_reduce_(0, inverse, order, reduce="amin")
    mean_pts = (sums / counts.unsqueeze(1)).float().numpy()
    mean_col = torch.round(col / counts.unsqueeze(1)).clamp(0, 255).to(torch.uint8).numpy()
    return mean_pts, mean_col, np.asarray(view_ids)[first.numpy()].astype(np.int32)


def oriented_normals(points: np.ndarray, eye: np.ndarray, knn: int) -> np.ndarray:
    """Unit normals from the k nearest neighbours (PCA, open3d), each flipped to face its ``eye``.

    Args:
        points: (N, 3) float world points.
        eye: (N, 3) for each point, the centre of a camera that saw it.
        knn: neighbours per point, >= 3.

    Returns:
        (N, 3) float32 unit normals with ``dot(n, eye - p) >= 0``.
    """
    check_shapes([(points, "N 3", "points"), (eye, "N 3", "eye")])
    require(knn >= 3, ConfigError, f"normals need at least 3 neighbours, got knn={knn}")
    if len(points) == 0:
        return np.zeros((0, 3), dtype=np.float32)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=knn))
    normals = np.asarray(pcd.normals)
    flip = np.einsum("ij,ij->i", normals, np.asarray(eye, dtype=np.float64) - points) < 0
    normals[flip] *= -1
    return normals.astype(np.float32)
