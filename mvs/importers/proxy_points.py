"""Stand-in scene points for view selection when a format gives cameras but no sparse points.

Baseline-angle view scores need points the views share. Without a sparse reconstruction, points
sampled inside a bounding box, or along each camera's rays within its depth range, stand in for
them; :func:`mvs.view_selection.visibility` then counts a point as seen by a view when it
projects inside the image in front of the camera (occlusion is ignored).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mvs.importers.calibrated_image import CalibratedImage
from mvs.importers.depth_range import box_corners

BOX_SAMPLES_PER_AXIS = 12
FRUSTUM_GRID = (12, 9)
FRUSTUM_DEPTHS = 5


def box_samples(box_min: np.ndarray, box_max: np.ndarray, per_axis: int = BOX_SAMPLES_PER_AXIS) -> np.ndarray:
    """(per_axis**3, 3) centres of a regular grid of cells filling the box with (3,) corners."""
    corners = box_corners(box_min, box_max)
    lo, hi = corners.min(0), corners.max(0)
    t = (np.arange(per_axis) + 0.5) / per_axis
    axes = [lo[i] + t * (hi[i] - lo[i]) for i in range(3)]
    grid = np.meshgrid(*axes, indexing="ij")
    return np.stack([g.reshape(-1) for g in grid], 1)


def frustum_samples(
    images: Sequence[CalibratedImage],
    depth_ranges: Sequence[tuple[float, float]],
    grid: tuple[int, int] = FRUSTUM_GRID,
    depths: int = FRUSTUM_DEPTHS,
) -> np.ndarray:
    """(V * grid_w * grid_h * depths, 3) world points on each view's rays, inverse-depth spaced in its range."""
    gw, gh = grid
    out = []
    for image, (dmin, dmax) in zip(images, depth_ranges, strict=True):
        u = (np.arange(gw) + 0.5) / gw * image.width - 0.5
        v = (np.arange(gh) + 0.5) / gh * image.height - 0.5
        uu, vv = np.meshgrid(u, v, indexing="xy")
        pixels = np.stack([uu.reshape(-1), vv.reshape(-1), np.ones(uu.size)], 0)
        rays = np.linalg.inv(image.K) @ pixels  # (3, P), z = 1
        z = 1.0 / np.linspace(1.0 / dmin, 1.0 / dmax, depths)
        cam_points = (rays[:, None, :] * z[None, :, None]).reshape(3, -1)
        world_T_cam = np.linalg.inv(image.cam_T_world)
        out.append((world_T_cam[:3, :3] @ cam_points + world_T_cam[:3, 3:4]).T)
    return np.concatenate(out, 0)
