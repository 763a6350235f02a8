"""Synthetic pinhole cameras: realistic intrinsics and look-at poses.

Convention: OpenCV camera axes (x right, y down, z forward); ``cam_T_world`` maps world to camera;
the world is z-up. Pixel centres have integer coordinates (as in :mod:`mvs.geometry`), so the image
centre of a W x H image is ((W - 1) / 2, (H - 1) / 2).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mvs.check import check_shapes, require
from mvs.errors import ConfigError

FOV_RANGE_DEG = (40.0, 70.0)
"""Horizontal field of view of the drawn intrinsics."""


def intrinsics(width: int, height: int, fov_deg: float, cx: float | None = None, cy: float | None = None,
               aspect: float = 1.0) -> np.ndarray:
    """(3, 3) K for a horizontal field of view; principal point at the image centre unless given.

    Args:
        aspect: fy / fx (1 for square pixels).
    """
    require(0.0 < fov_deg < 180.0, ConfigError, f"intrinsics: fov_deg must be in (0, 180), got {fov_deg}")
    fx = 0.5 * width / np.tan(np.radians(0.5 * fov_deg))
    K = np.eye(3)
    K[0, 0], K[1, 1] = fx, fx * aspect
    K[0, 2] = 0.5 * (width - 1) if cx is None else cx
    K[1, 2] = 0.5 * (height - 1) if cy is None else cy
    return K


def random_intrinsics(rng: np.random.Generator, width: int, height: int,
                      fov_range_deg: tuple[float, float] = FOV_RANGE_DEG) -> np.ndarray:
    """(3, 3) K of a real-looking camera: fov in ``fov_range_deg``, principal point within 2% of the
    centre, square pixels to within 0.5%."""
    fov = rng.uniform(*fov_range_deg)
    cx = 0.5 * (width - 1) + rng.uniform(-0.02, 0.02) * width
    cy = 0.5 * (height - 1) + rng.uniform(-0.02, 0.02) * height
    return intrinsics(width, height, fov, cx, cy, aspect=1.0 + rng.uniform(-0.005, 0.005))


def look_at(eye: Sequence[float], target: Sequence[float], up: Sequence[float] = (0.0, 0.0, 1.0),
            roll: float = 0.0) -> np.ndarray:
    """(4, 4) cam_T_world of a camera at ``eye`` looking at ``target``.

    Args:
        up: world direction that appears upwards in the image (must not be parallel to the view).
        roll: rotation about the optical axis, radians (positive turns the image clockwise).
    """
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    require(np.linalg.norm(z) > 0, ConfigError, f"look_at: eye and target coincide at {eye.tolist()}")
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    require(np.linalg.norm(x) > 1e-9, ConfigError, f"look_at: view direction {z.tolist()} is parallel to up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    cam_T_world = np.eye(4)
    cam_T_world[:3, :3] = np.stack([x, y, z])
    cam_T_world[:3, 3] = -cam_T_world[:3, :3] @ eye
    return cam_T_world


def camera_rays(K: np.ndarray, cam_T_world: np.ndarray, view: np.ndarray, u: np.ndarray,
                v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World rays through pixel positions of several cameras.

    Args:
        K: (V, 3, 3) intrinsics.
        cam_T_world: (V, 4, 4) world -> camera.
        view: (N,) int camera index of each ray.
        u, v: (N,) pixel coordinates (column, row; integers are pixel centres).

    Returns:
        origins (N, 3) and directions (N, 3), float64. Directions are ``world_R_cam K^-1 (u, v, 1)``:
        their camera-frame z component is 1, so a hit's ray parameter is its z-depth.
    """
    check_shapes([(K, "V 3 3", "K"), (cam_T_world, "V 4 4", "cam_T_world"), (view, "N", "view"),
                  (u, "N", "u"), (v, "N", "v")])
    K_inv = np.linalg.inv(K)
    K_inv[:, 2] = (0.0, 0.0, 1.0)  # exact for K with last row (0 0 1): keeps the z component at 1
    pix = np.stack([u, v, np.ones_like(u)], axis=-1).astype(np.float64)
    cam_dirs = np.einsum("nij,nj->ni", K_inv[view], pix)
    R, t = cam_T_world[:, :3, :3], cam_T_world[:, :3, 3]
    dirs = np.einsum("nji,nj->ni", R[view], cam_dirs)
    centres = -np.einsum("vji,vj->vi", R, t)
    return centres[view], dirs
