"""Reconstruction metrics: depth errors, point-cloud accuracy/completeness/F-score, and ``metrics.json``."""

from mvs.metrics.depth import view_depth_scores
from mvs.metrics.points import PointErrors, PointMetricParams, default_tau, nearest_distances, point_errors
from mvs.metrics.report import METRICS_FILE, compute_metrics, write_metrics

__all__ = [
    "METRICS_FILE",
    "PointErrors",
    "PointMetricParams",
    "compute_metrics",
    "default_tau",
    "nearest_distances",
    "point_errors",
    "view_depth_scores",
    "write_metrics",
]
