"""``metrics.json``: what a reconstruction measured about itself, per view and per scene.

Written next to the depth maps by the engine (``mvs.metrics.compute_metrics``), served by the service and
read by the client. The quality sections (``depth``, ``points`` and each view's ``depth``) are present only
when the scene holds ground truth (``gt_depths/``, ``gt_points.ply``).

The JSON schema of this model is stored in ``api_schemas/metrics.schema.json``; regenerate it with
``python -m api_schemas.metrics`` after changing the model (a test compares the two).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from api_schemas.jobs import FusionMode

SCHEMA_PATH = Path(__file__).with_name("metrics.schema.json")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class DepthMetrics(_Strict):
    """Depth maps against ground-truth depth, at the depth maps' resolution (ground truth resized nearest)."""

    pixels: int = Field(ge=0, description="Pixels with a valid ground-truth depth.")
    coverage: float = Field(ge=0.0, le=1.0, description="Share of those pixels with a predicted depth.")
    abs_rel: float | None = Field(
        ge=0.0,
        description="Mean |d - d_gt| / d_gt over those pixels, a missing prediction counting as 1 (null: none).",
    )
    within_1pct: float = Field(ge=0.0, le=1.0, description="Share of ground-truth pixels with relative error < 1 %.")
    within_2pct: float = Field(ge=0.0, le=1.0, description="Share of ground-truth pixels with relative error < 2 %.")
    within_5pct: float = Field(ge=0.0, le=1.0, description="Share of ground-truth pixels with relative error < 5 %.")


class PointMetrics(_Strict):
    """The fused cloud against the ground-truth cloud; distances in scene units, capped at ``cap``."""

    tau: float = Field(gt=0.0, description="Distance bound of precision and recall.")
    cap: float = Field(gt=0.0, description="Nearest-neighbour distances are clamped at this value.")
    voxel: float | None = Field(gt=0.0, description="Voxel both clouds were averaged in first (null: none).")
    reconstruction_points: int = Field(ge=0, description="Reconstructed points compared (after downsampling).")
    gt_points: int = Field(ge=1, description="Ground-truth points compared (after downsampling).")
    accuracy: float | None = Field(
        ge=0.0, description="Mean distance reconstruction -> ground truth (null for an empty reconstruction)."
    )
    completeness: float = Field(ge=0.0, description="Mean distance ground truth -> reconstruction.")
    overall: float | None = Field(ge=0.0, description="(accuracy + completeness) / 2.")
    precision: float = Field(ge=0.0, le=1.0, description="Share of reconstructed points within tau of the truth.")
    recall: float = Field(ge=0.0, le=1.0, description="Share of ground-truth points within tau of the reconstruction.")
    fscore: float = Field(ge=0.0, le=1.0, description="2 P R / (P + R).")


class ViewMetrics(_Strict):
    """One view."""

    id: int = Field(ge=0, description="View id.")
    seconds: float | None = Field(ge=0.0, description="Depth estimation wall time (null: not estimated here).")
    fusion_seconds: float | None = Field(ge=0.0, description="Fusion wall time of this reference view.")
    kept_share: float | None = Field(ge=0.0, le=1.0, description="Share of its depth map's pixels kept by fusion.")
    mean_confidence: float | None = Field(ge=0.0, le=1.0, description="Mean confidence over its valid pixels.")
    fused_points: int | None = Field(ge=0, description="Points it contributed (before voxel averaging).")
    depth: DepthMetrics | None = Field(description="Its depth errors, when ground-truth depth exists.")


class SceneMetrics(_Strict):
    """The whole scene."""

    views: int = Field(ge=0, description="Views with a depth map.")
    missing_views: list[int] = Field(description="Scene views without a depth map (left out of fusion).")
    points: int | None = Field(ge=0, description="Points in points.ply (null: not fused).")
    fusion_seconds: float | None = Field(ge=0.0, description="Fusion wall time, reading and writing included.")
    depth_seconds: float | None = Field(ge=0.0, description="Depth estimation wall time of all views.")


class FusionSettings(_Strict):
    """The fusion settings used (mirrors ``mvs.fusion.FusionParams``), so a cloud can be reproduced."""

    mode: FusionMode
    mu_min: int
    mu_max: int
    eps_per_mu: float
    eta_per_mu: float
    tau0: float
    tau_scale: float
    d2hc_prob: float
    fixed_reproj_px: float
    fixed_rel_depth: float
    fixed_prob: float
    fixed_min_views: int
    num_src: int
    voxel_size: float | None
    normals: bool
    normals_knn: int
    pixel_chunk: int
    device: str


class ReconstructionMetrics(_Strict):
    """The content of ``metrics.json``."""

    format_version: Literal[1] = 1
    views: list[ViewMetrics] = Field(description="Per view, by increasing id.")
    scene: SceneMetrics
    fusion: FusionSettings | None = Field(description="Fusion settings (null: not fused).")
    depth: DepthMetrics | None = Field(description="Depth errors pooled over all views (pixel-weighted).")
    points: PointMetrics | None = Field(description="Point-cloud errors, when a ground-truth cloud exists.")
    warnings: list[str] = Field(
        default_factory=list, description="What looks wrong with the result (an empty point cloud...), likely causes."
    )


def schema_text() -> str:
    """The JSON schema of :class:`ReconstructionMetrics`, as stored in ``metrics.schema.json``."""
    return json.dumps(ReconstructionMetrics.model_json_schema(), indent=2, sort_keys=True) + "\n"


if __name__ == "__main__":
    target = Path(sys.argv[1]) if len(sys.argv) > 1 else SCHEMA_PATH
    target.write_text(schema_text(), encoding="utf-8")
