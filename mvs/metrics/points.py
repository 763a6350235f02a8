"""Point-cloud errors against a ground-truth cloud (DTU distances and Tanks-and-Temples scores).

- accuracy: mean distance from each reconstructed point to its nearest ground-truth point;
- completeness: mean distance from each ground-truth point to its nearest reconstructed point;
- overall: their mean;
- precision / recall: share of reconstructed / ground-truth points within ``tau`` of the other cloud;
- F-score: ``2 P R / (P + R)``.

Distances are *capped* at ``cap`` (clamped, not dropped): an outlier or a hole costs ``cap`` and no more, so a
few far outliers cannot dominate the mean, and dropping them (DTU's evaluation excludes distances above
20 mm) cannot hide them either.

Defaults scale with the scene: ``tau`` is 0.5 % of the diagonal of the ground-truth cloud's bounding box
(a 2 m object gets 1 cm), ``cap = 10 tau``, and both clouds are averaged in voxels of ``tau / 4`` before
measuring (DTU downsamples to 0.2 mm too), so the cost does not grow with the density of the reconstruction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from mvs.check import check_shape, require
from mvs.errors import ConfigError, SceneError

TAU_SHARE_OF_DIAGONAL = 0.005
"""Default ``tau`` as a share of the ground-truth bounding-box diagonal."""


@dataclass(frozen=True)
class PointMetricParams:
    """Settings of the point-cloud metrics.

    Attributes:
        tau: distance bound of precision and recall, scene units; None for 0.5 % of the ground-truth
            bounding-box diagonal.
        cap_factor: distances are clamped at ``cap_factor * tau``.
        voxel_factor: both clouds are averaged in voxels of ``voxel_factor * tau`` first; None to use the
            points as they are.
    """

    tau: float | None = None
    cap_factor: float = 10.0
    voxel_factor: float | None = 0.25

    def __post_init__(self) -> None:
        require(self.tau is None or self.tau > 0, ConfigError, f"metrics tau must be > 0, got {self.tau}")
        require(self.cap_factor >= 1, ConfigError, f"metrics cap_factor must be >= 1, got {self.cap_factor}")
        require(
            self.voxel_factor is None or self.voxel_factor > 0,
            ConfigError,
            f"metrics voxel_factor must be > 0 or None, got {self.voxel_factor}",
        )


@dataclass(frozen=True)
class PointErrors:
    """Point-cloud metrics; distances in scene units.

    Attributes:
        tau, cap, voxel: the distance bound, the clamp and the downsampling voxel (None: none) used.
        reconstruction_points, gt_points: points compared (after downsampling).
        accuracy: capped mean distance reconstruction -> ground truth (None for an empty reconstruction).
        completeness: capped mean distance ground truth -> reconstruction.
        overall: mean of accuracy and completeness (None for an empty reconstruction).
        precision, recall, fscore: Tanks-and-Temples scores at ``tau``, in [0, 1].
    """

    tau: float
    cap: float
    voxel: float | None
    reconstruction_points: int
    gt_points: int
    accuracy: float | None
    completeness: float
    overall: float | None
    precision: float
    recall: float
    fscore: float


def bounding_diagonal(points: np.ndarray) -> float:
    """Length of the diagonal of the axis-aligned bounding box of (N, 3) points."""
    check_shape(points, "N 3", "points")
    require(len(points) > 0, SceneError, "cannot measure the scale of an empty point cloud")
    return float(np.linalg.norm(points.max(axis=0).astype(np.float64) - points.min(axis=0)))


def default_tau(gt_points: np.ndarray) -> float:
    """0.5 % of the ground-truth cloud's bounding-box diagonal, (N, 3) points."""
    return TAU_SHARE_OF_DIAGONAL * bounding_diagonal(gt_points)


def _cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))


def nearest_distances(query: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Distance from each query point to its nearest target point (open3d KD-tree).

    Args:
        query: (N, 3) points.
        target: (M, 3) points, M >= 1.

    Returns:
        (N,) float64 distances.
    """
    check_shape(query, "N 3", "query")
    check_shape(target, "M 3", "target")
    require(len(target) > 0, SceneError, "nearest distances to an empty point cloud are undefined")
    if len(query) == 0:
        return np.zeros(0)
    return np.asarray(_cloud(query).compute_point_cloud_distance(_cloud(target)))


def downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """(N, 3) points averaged per voxel of edge ``voxel`` (open3d) -> (M, 3) float64, M <= N."""
    check_shape(points, "N 3", "points")
    if len(points) == 0:
        return np.zeros((0, 3))
    return np.asarray(_cloud(points).voxel_down_sample(voxel).points)


def point_errors(
    reconstruction: np.ndarray, gt_points: np.ndarray, params: PointMetricParams | None = None
) -> PointErrors:
    """Accuracy, completeness, precision, recall and F-score of a reconstruction.

    Args:
        reconstruction: (N, 3) reconstructed points (may be empty).
        gt_points: (M, 3) ground-truth points, M >= 1.
        params: tau, cap and downsampling (defaults: see the module docstring).

    Returns:
        The metrics.

    Raises:
        SceneError: an empty ground-truth cloud.
    """
    params = params or PointMetricParams()
    check_shape(reconstruction, "N 3", "reconstruction")
    check_shape(gt_points, "M 3", "gt_points")
    require(len(gt_points) > 0, SceneError, "the ground-truth point cloud is empty")
    tau = params.tau if params.tau is not None else default_tau(gt_points)
    require(tau > 0, SceneError, "the ground-truth point cloud has no extent (all points equal); pass tau")
    cap = params.cap_factor * tau
    voxel = None if params.voxel_factor is None else params.voxel_factor * tau
    if voxel is not None:
        reconstruction, gt_points = downsample(reconstruction, voxel), downsample(gt_points, voxel)

    gt_to_rec = nearest_distances(gt_points, reconstruction) if len(reconstruction) else np.full(len(gt_points), np.inf)
    completeness = float(np.minimum(gt_to_rec, cap).mean())
    recall = float((gt_to_rec < tau).mean())
    if len(reconstruction):
        rec_to_gt = nearest_distances(reconstruction, gt_points)
        accuracy = float(np.minimum(rec_to_gt, cap).mean())
        precision = float((rec_to_gt < tau).mean())
        overall = (accuracy + completeness) / 2
    else:
        accuracy, precision, overall = None, 0.0, None
    fscore = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return PointErrors(
        tau=tau,
        cap=cap,
        voxel=voxel,
        reconstruction_points=len(reconstruction),
        gt_points=len(gt_points),
        accuracy=accuracy,
        completeness=completeness,
        overall=overall,
        precision=precision,
        recall=recall,
        fscore=fscore,
    )
