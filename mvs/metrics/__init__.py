"""Reconstruction metrics: depth errors, point-cloud accuracy/completeness/F-score, and ``metrics.json``.

The bottom of the engine's scoring: :mod:`mvs.metrics.scores` (the depth figures and the resampling of the
ground truth, numpy only) is what the evaluation harness (:mod:`mvs.evaluation`), the trainer and
``metrics.json`` share. The names below load on first use, so importing :mod:`mvs.metrics.scores` does not
load open3d (:mod:`mvs.metrics.points`).
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "view_depth_scores": "mvs.metrics.depth",
    "PointErrors": "mvs.metrics.points",
    "PointMetricParams": "mvs.metrics.points",
    "default_tau": "mvs.metrics.points",
    "nearest_distances": "mvs.metrics.points",
    "point_errors": "mvs.metrics.points",
    "compute_metrics": "mvs.metrics.report",
    "write_metrics": "mvs.metrics.report",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'mvs.metrics' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)
