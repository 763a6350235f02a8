"""Depth ranges of imported views: from sparse points, from a bounding box, or from the camera layout.

All depths are z in the camera frame (metric, along the optical axis), as in MVSNet camera files.
"""

from __future__ import annotations

import numpy as np

from mvs.check import check_shape, check_shapes
from mvs.errors import CameraError, ConfigError

POINT_MARGIN = 0.25
"""colmap2mvsnet's margin: the range is [0.75 * 1st percentile, 1.25 * 99th percentile]."""
BOX_MARGIN = 0.02
"""A bounding box's corners already enclose the object: only a small safety margin."""
RIG_RATIO = 2.0
"""Without points or a box: the range is [z / ratio, z * ratio] around the cameras' convergence point."""
MIN_POINTS = 8
"""Fewest sparse points in front of a camera for percentiles to mean anything."""


def _check_margin(margin: float) -> None:
    if not 0.0 <= margin < 1.0:
        raise ConfigError(f"depth range margin must be in [0, 1), got {margin}")


def camera_depths(cam_T_world: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,) depths z of (N, 3) world ``points`` in the camera of (4, 4) ``cam_T_world``."""
    check_shapes([(cam_T_world, "4 4", "cam_T_world"), (points, "N 3", "points")])
    return points @ cam_T_world[2, :3] + cam_T_world[2, 3]


def range_from_points(
    cam_T_world: np.ndarray,
    points: np.ndarray,
    *,
    low_percentile: float = 1.0,
    high_percentile: float = 99.0,
    margin: float = POINT_MARGIN,
    view: str = "view",
) -> tuple[float, float]:
    """Depth range of a view from the sparse points it sees (colmap2mvsnet's rule).

    The ``low_percentile`` / ``high_percentile`` depths of the points in front of the camera, widened
    to ``[(1 - margin) * low, (1 + margin) * high]``.

    Args:
        cam_T_world: (4, 4) world -> camera.
        points: (N, 3) world positions of the points this view observes.
        view: the view's name, for messages.

    Raises:
        CameraError: fewer than :data:`MIN_POINTS` points lie in front of the camera.
        ConfigError: a margin outside [0, 1) or percentiles out of order.
    """
    _check_margin(margin)
    if not 0.0 <= low_percentile < high_percentile <= 100.0:
        raise ConfigError(f"percentiles must satisfy 0 <= low < high <= 100, got {low_percentile}, {high_percentile}")
    z = camera_depths(cam_T_world, points)
    z = z[np.isfinite(z) & (z > 0)]
    if len(z) < MIN_POINTS:
        raise CameraError(
            f"{view}: only {len(z)} sparse points lie in front of the camera (at least {MIN_POINTS} needed "
            f"for a depth range); give a bounding box or a depth range instead"
        )
    low, high = np.percentile(z, [low_percentile, high_percentile])
    if high <= low:
        high = low * (1.0 + 1e-3)
    return float(low * (1.0 - margin)), float(high * (1.0 + margin))


def box_corners(box_min: np.ndarray, box_max: np.ndarray) -> np.ndarray:
    """(8, 3) corners of the axis-aligned box with (3,) ``box_min`` and ``box_max`` (world).

    Raises:
        ConfigError: a coordinate of ``box_min`` is not below that of ``box_max``.
    """
    check_shapes([(box_min, "3", "box_min"), (box_max, "3", "box_max")])
    lo, hi = np.asarray(box_min, np.float64), np.asarray(box_max, np.float64)
    if not np.all(np.isfinite(lo) & np.isfinite(hi)) or np.any(lo >= hi):
        raise ConfigError(f"bounding box needs finite min < max per axis, got min {lo.tolist()} max {hi.tolist()}")
    pick = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    return np.where(pick == 0, lo, hi)


def range_from_box(
    cam_T_world: np.ndarray,
    box_min: np.ndarray,
    box_max: np.ndarray,
    *,
    margin: float = BOX_MARGIN,
    view: str = "view",
) -> tuple[float, float]:
    """Depth range of a view from an axis-aligned world bounding box: the z range of its 8 corners.

    Args:
        cam_T_world: (4, 4) world -> camera.
        box_min: (3,) lower world corner.
        box_max: (3,) upper world corner.
        view: the view's name, for messages.

    Raises:
        CameraError: part of the box lies behind the camera (the camera is inside or beside it).
        ConfigError: a degenerate box or a margin outside [0, 1).
    """
    _check_margin(margin)
    check_shape(cam_T_world, "4 4", "cam_T_world")
    z = camera_depths(cam_T_world, box_corners(box_min, box_max))
    if z.min() <= 0:
        raise CameraError(
            f"{view}: the bounding box reaches behind the camera (nearest corner at depth {z.min():.4g}); "
            f"the box must lie in front of every camera, or give a depth range instead"
        )
    return float(z.min() * (1.0 - margin)), float(z.max() * (1.0 + margin))


def convergence_point(cams_T_world: np.ndarray) -> np.ndarray:
    """(3,) world point nearest (least squares) to the optical axes of (V, 4, 4) ``cams_T_world``.

    Raises:
        CameraError: the axes are (nearly) parallel, so they have no single nearest point.
    """
    check_shape(cams_T_world, "V 4 4", "cams_T_world")
    R, t = cams_T_world[:, :3, :3], cams_T_world[:, :3, 3]
    centers = -np.einsum("vji,vj->vi", R, t)
    axes = R[:, 2, :]  # the camera z axis in world coordinates
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for c, d in zip(centers, axes, strict=True):
        M = np.eye(3) - np.outer(d, d)
        A += M
        b += M @ c
    eig = np.linalg.eigvalsh(A)
    if eig[0] < 1e-6 * max(eig[-1], 1e-12):
        raise CameraError(
            "the cameras' optical axes are (nearly) parallel, so no depth range follows from their layout; "
            "give a bounding box or a depth range"
        )
    return np.linalg.solve(A, b)


def range_from_rig(
    cam_T_world: np.ndarray, center: np.ndarray, *, ratio: float = RIG_RATIO, view: str = "view"
) -> tuple[float, float]:
    """A wide depth range around the depth z of a (3,) world ``center``: ``[z / ratio, z * ratio]``.

    Args:
        cam_T_world: (4, 4) world -> camera.
        center: (3,) a point the cameras look at, e.g. :func:`convergence_point`.

    Raises:
        CameraError: the centre lies behind the camera.
        ConfigError: ``ratio`` <= 1.
    """
    if ratio <= 1.0:
        raise ConfigError(f"depth ratio must be > 1, got {ratio}")
    check_shape(center, "3", "center")
    z = float(camera_depths(cam_T_world, np.asarray(center, np.float64)[None])[0])
    if z <= 0:
        raise CameraError(
            f"{view}: the point the cameras converge on lies behind this camera (depth {z:.4g}); "
            f"give a bounding box or a depth range"
        )
    return z / ratio, z * ratio
