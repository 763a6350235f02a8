"""``metrics.json`` of a reconstruction: timings, fusion statistics and, with ground truth, quality figures.

The file follows :class:`api_schemas.metrics.ReconstructionMetrics` (the service and client read it).
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from api_schemas.metrics import (
    DepthMetrics,
    FusionSettings,
    PointMetrics,
    ReconstructionMetrics,
    SceneMetrics,
    ViewMetrics,
)
from mvs.io.layout import METRICS_FILE, POINTS_FILE, view_files
from mvs.io.ply import read_ply
from mvs.metrics.depth import view_depth_scores
from mvs.metrics.points import PointMetricParams, point_errors
from mvs.metrics.scores import DepthScores
from mvs.scene import Scene

if TYPE_CHECKING:  # metrics read fusion's report; they do not import fusion
    from mvs.fusion.scene_fusion import FusionReport


def _depth_model(scores: DepthScores) -> DepthMetrics:
    """The schema's depth section; figures without pixels (NaN) are 0 shares and a null abs_rel."""

    def share(value: float) -> float:
        return 0.0 if math.isnan(value) else value

    return DepthMetrics(
        pixels=scores.pixels,
        coverage=share(scores.coverage),
        abs_rel=None if math.isnan(scores.abs_rel) else scores.abs_rel,
        within_1pct=share(scores.within(0.01)),
        within_2pct=share(scores.within(0.02)),
        within_5pct=share(scores.within(0.05)),
    )


def compute_metrics(
    scene: Scene,
    out_dir: str | Path,
    fusion: FusionReport | None = None,
    *,
    depth_dir: str | Path | None = None,
    view_seconds: Mapping[int, float] | None = None,
    depth_seconds: float | None = None,
    point_params: PointMetricParams | None = None,
) -> ReconstructionMetrics:
    """Measure a reconstruction and write ``out_dir/metrics.json``.

    Args:
        scene: the scene (ground truth from ``scene.gt_depth_dir`` and ``scene.gt_points_path`` when present).
        out_dir: the output folder; ``metrics.json`` is written there.
        fusion: the report of :func:`mvs.fusion.fuse_depth_dir` (None: not fused; per-view fusion figures
            are then null). Its ``ply_path`` is the cloud measured; without it, ``out_dir/points.ply``.
        depth_dir: the folder holding ``depths/`` (default ``out_dir``).
        view_seconds: depth-estimation seconds per view id.
        depth_seconds: depth-estimation seconds of the whole scene.
        point_params: settings of the point-cloud metrics.

    Returns:
        The metrics, as written.

    Raises:
        PLYError: an unreadable ``points.ply`` or ``gt_points.ply``.
        SceneError: an empty ground-truth cloud.
    """
    out_dir = Path(out_dir)
    depth_dir = Path(depth_dir) if depth_dir is not None else out_dir
    view_seconds = dict(view_seconds or {})
    with_depth = [v for v in scene.view_ids if view_files(depth_dir, v)[0].is_file()]
    fused = fusion.views if fusion is not None else {}
    ids = sorted(set(with_depth) | set(fused) | set(view_seconds))

    views, errors = [], []
    for v in ids:
        err = view_depth_scores(scene, depth_dir, v)
        if err is not None:
            errors.append(err)
        stats = fused.get(v)
        views.append(
            ViewMetrics(
                id=v,
                seconds=view_seconds.get(v),
                fusion_seconds=stats.seconds if stats else None,
                kept_share=stats.kept_share if stats else None,
                mean_confidence=float(np.clip(stats.mean_confidence, 0.0, 1.0)) if stats else None,
                fused_points=stats.kept if stats else None,
                depth=_depth_model(err) if err is not None else None,
            )
        )

    ply_path = fusion.ply_path if fusion is not None else out_dir / POINTS_FILE
    points = None
    num_points = fusion.points if fusion is not None else None
    if ply_path.is_file() and (scene.gt_points_path is not None or num_points is None):
        cloud = read_ply(ply_path)
        num_points = len(cloud)
        if scene.gt_points_path is not None:
            pe = point_errors(cloud.points, read_ply(scene.gt_points_path).points, point_params)
            points = PointMetrics(**dataclasses.asdict(pe))

    metrics = ReconstructionMetrics(
        views=views,
        scene=SceneMetrics(
            views=len(with_depth),
            missing_views=sorted(set(scene.view_ids) - set(with_depth)),
            points=num_points,
            fusion_seconds=fusion.seconds if fusion is not None else None,
            depth_seconds=depth_seconds,
        ),
        fusion=FusionSettings(**dataclasses.asdict(fusion.params)) if fusion is not None else None,
        depth=_depth_model(sum(errors, DepthScores())) if errors else None,
        points=points,
    )
    write_metrics(out_dir / METRICS_FILE, metrics)
    return metrics


def write_metrics(path: str | Path, metrics: ReconstructionMetrics) -> None:
    """Write ``metrics.json`` atomically (a temporary file renamed into place)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(metrics.model_dump_json(indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)
