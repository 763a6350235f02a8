"""The scene-level pipeline: per-view NR2-Net depth, then dynamic fusion and metrics.

Output layout of ``out_dir`` (the names: :mod:`mvs.io.layout`)::

    depths/{id:08d}.pfm        metric depth at the processed resolution
    confidence/{id:08d}.pfm    confidence in [0, 1] (the rule of ``params.confidence``)
    cams/{id:08d}_cam.txt      the cameras used (K at the processed resolution)
    previews/{id:08d}_depth.png, previews/{id:08d}_confidence.png
    points.ply                 fused coloured point cloud
    metrics.json               timings, per-view statistics and, with ground truth, quality figures

Every file is written atomically, so a view whose depth and confidence files exist is complete; with
``skip_existing`` a re-run (after a crash, or a worker that died) does not recompute it.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from api_schemas.metrics import ReconstructionMetrics
from mvs.errors import MVSError, SceneError
from mvs.fusion import FusionParams, FusionReport, fuse_depth_dir
from mvs.inference import DepthEstimator, InferenceOptions
from mvs.io.cams import write_cam
from mvs.io.layout import METRICS_FILE, VIEW_DIRS, ViewFiles, view_done, view_files
from mvs.io.pfm import write_pfm
from mvs.metrics import compute_metrics
from mvs.metrics.report import write_metrics
from mvs.model.checkpoint import load_model
from mvs.model.nr2net import NR2Net
from mvs.params import ReconstructParams
from mvs.previews import write_view_previews
from mvs.scene import Scene, load_scene, prepare_view

STAGES = ("loading", "depth", "fusion", "metrics", "done")


class Canceled(MVSError):
    """The caller asked to stop (checked between views)."""


@dataclass(frozen=True)
class ProgressEvent:
    """What the pipeline reports as it goes.

    Attributes:
        stage: one of STAGES. views_done / views_total: depth maps finished so far / to do.
        view_id: the view just finished (stage "depth"). view_seconds: its wall time (None if skipped).
        message: a human-readable line.
    """

    stage: str
    views_done: int
    views_total: int
    view_id: int | None = None
    view_seconds: float | None = None
    message: str = ""


@dataclass
class DepthReport:
    """Result of the depth stage: seconds per computed view, and the views skipped as already done."""

    view_seconds: dict[int, float] = field(default_factory=dict)
    skipped: list[int] = field(default_factory=list)
    precision: str = "fp32"
    device: str = "cpu"

    @property
    def seconds(self) -> float:
        return float(sum(self.view_seconds.values()))


def estimate_depths(
    scene: Scene,
    out_dir: str | os.PathLike,
    params: ReconstructParams,
    model: NR2Net,
    *,
    progress: Callable[[ProgressEvent], None] | None = None,
    should_cancel: Callable[[], bool] | None = None,
    skip_existing: bool = True,
    on_view_written: Callable[[int, ViewFiles], None] | None = None,
) -> DepthReport:
    """Depth and confidence for the reference views of a loaded scene, written to ``out_dir`` view by view.

    Args:
        scene: a validated scene; ``params.views`` (or all its views) are the references.
        out_dir: output folder (created).
        params: reconstruction parameters.
        model: a loaded network.
        progress: receives a :class:`ProgressEvent` after each view.
        should_cancel: polled before each view; True raises :class:`Canceled`.
        skip_existing: do not recompute views whose files already exist.
        on_view_written: called with (view id, its files) after a view's files are written.
    """
    out = Path(out_dir)
    for sub in VIEW_DIRS:
        (out / sub).mkdir(parents=True, exist_ok=True)
    estimator = DepthEstimator(model, InferenceOptions.of(params))
    report = DepthReport(precision=estimator.precision, device=str(estimator.device))
    refs = list(params.views) if params.views is not None else scene.view_ids
    todo = [v for v in refs if not (skip_existing and view_done(out, v))]
    report.skipped = [v for v in refs if v not in todo]
    total = len(refs)
    done = len(report.skipped)
    if progress:
        progress(ProgressEvent("depth", done, total, message=f"{len(todo)} view(s) to compute, {done} already done"))
    needed = set(todo)
    for v in todo:
        needed.update(scene.view(v).source_ids[: params.num_src])
    for v in sorted(needed):
        image, camera = prepare_view(scene, v, params.max_dim)
        estimator.add_view(v, image, camera)
    cameras = {v: estimator.camera(v) for v in needed}
    remaining_uses = {v: 0 for v in needed}
    for v in todo:
        for s in [v, *scene.view(v).source_ids[: params.num_src]]:
            remaining_uses[s] += 1
    for v in todo:
        if should_cancel is not None and should_cancel():
            raise Canceled(f"canceled before view {v} ({done} of {total} views done)")
        sources = scene.view(v).source_ids[: params.num_src]
        result = estimator.estimate(v, sources)
        paths = view_files(out, v)
        write_pfm(paths.depth, result.depth)
        write_pfm(paths.confidence, result.confidence)
        write_cam(paths.cam, cameras[v], num_depth=params.num_depth)
        cam = cameras[v]
        write_view_previews(out, v, result.depth, result.confidence, (cam.depth_min, cam.depth_max))
        report.view_seconds[v] = result.seconds
        done += 1
        for s in [v, *sources]:  # free features no later view needs
            remaining_uses[s] -= 1
            if remaining_uses[s] == 0:
                estimator.release([s])
        if on_view_written is not None:
            on_view_written(v, paths)
        if progress:
            progress(ProgressEvent("depth", done, total, view_id=v, view_seconds=result.seconds,
                                   message=f"view {v}: {result.seconds:.2f} s"))
    return report


def load_engine_model(checkpoint: str | os.PathLike | None = None) -> NR2Net:
    """The network of a checkpoint (None: the shipped one), on the CPU in eval mode."""
    model, _ = load_model(checkpoint)
    return model


def reconstruct_depths(
    scene_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    params: ReconstructParams,
    *,
    checkpoint: str | os.PathLike | None = None,
    model: NR2Net | None = None,
    progress: Callable[[ProgressEvent], None] | None = None,
    should_cancel: Callable[[], bool] | None = None,
    skip_existing: bool = True,
) -> tuple[Scene, DepthReport]:
    """Load and validate a scene (before any computation), then run the depth stage."""
    if progress:
        progress(ProgressEvent("loading", 0, 0, message=f"loading {scene_dir}"))
    scene = load_scene(scene_dir)
    if params.views is not None:
        unknown = sorted(set(params.views) - set(scene.view_ids))
        if unknown:
            raise SceneError(f"{scene_dir}: requested view(s) {unknown} are not in the scene (views {scene.view_ids})")
    if model is None:
        model = load_engine_model(checkpoint)
    report = estimate_depths(
        scene, out_dir, params, model, progress=progress, should_cancel=should_cancel, skip_existing=skip_existing
    )
    return scene, report


@dataclass
class ReconstructResult:
    """What :func:`reconstruct` did: the depth stage, the fusion and the metrics written."""

    out_dir: Path
    depth: DepthReport
    fusion: FusionReport
    metrics: ReconstructionMetrics

    def to_dict(self) -> dict:
        return {
            "out_dir": str(self.out_dir),
            "views_computed": sorted(self.depth.view_seconds),
            "views_skipped": self.depth.skipped,
            "seconds_per_view": {str(k): round(v, 4) for k, v in sorted(self.depth.view_seconds.items())},
            "depth_seconds": round(self.depth.seconds, 4),
            "precision": self.depth.precision,
            "device": self.depth.device,
            "points": self.fusion.points,
            "fusion_seconds": round(self.fusion.seconds, 4),
            "pointcloud": str(self.fusion.ply_path),
            "metrics": self.metrics.model_dump(mode="json"),
        }


EMPTY_CLOUD_WARNING = (
    "the fused point cloud is empty (0 points): no pixel passed the fusion's consistency checks. Likely causes: "
    "the depth range of the cameras (the last line of each cams/*_cam.txt) does not contain the scene; the "
    "cameras are not world-to-camera extrinsics with intrinsics for the images as stored; the source views in "
    "pair.txt do not see what the reference view sees; or the fusion is too strict for this scene (try "
    "fusion=fixed, more source views, or more views)"
)
"""Said in the CLI summary, the job log and ``metrics.json`` when fusion kept no point."""


def reconstruct(
    scene_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    params: ReconstructParams,
    *,
    checkpoint: str | os.PathLike | None = None,
    model: NR2Net | None = None,
    progress: Callable[[ProgressEvent], None] | None = None,
    should_cancel: Callable[[], bool] | None = None,
    skip_existing: bool = True,
) -> ReconstructResult:
    """Depth for every reference view, then dynamic fusion and metrics; see the module docstring for the layout.

    Fusion uses every depth map present in ``out_dir`` (those of this run and of earlier runs).
    """
    scene, report = reconstruct_depths(
        scene_dir,
        out_dir,
        params,
        checkpoint=checkpoint,
        model=model,
        progress=progress,
        should_cancel=should_cancel,
        skip_existing=skip_existing,
    )
    total = len(report.view_seconds) + len(report.skipped)
    if should_cancel is not None and should_cancel():
        raise Canceled(f"canceled before fusion ({total} of {total} views done)")
    if progress:
        progress(ProgressEvent("fusion", total, total, message=f"fusing ({params.fusion})"))
    fusion = fuse_depth_dir(scene, out_dir, out_dir, FusionParams(
        mode=params.fusion, fixed_rel_depth=params.fixed_rel_depth, fixed_reproj_px=params.fixed_reproj_px,
        fixed_min_views=params.fixed_min_views, fixed_prob=params.fixed_prob, device=params.device))
    warnings = [EMPTY_CLOUD_WARNING] if fusion.points == 0 else []
    if progress:
        summary = f"{fusion.points} points in {fusion.seconds:.1f} s"
        progress(ProgressEvent("metrics", total, total, message=f"warning: {warnings[0]}" if warnings else summary))
    metrics = compute_metrics(scene, out_dir, fusion, view_seconds=report.view_seconds, depth_seconds=report.seconds)
    if warnings:
        metrics = metrics.model_copy(update={"warnings": warnings})
        write_metrics(Path(out_dir) / METRICS_FILE, metrics)
    if progress:
        progress(ProgressEvent("done", total, total, message=f"point cloud {fusion.ply_path}"))
    return ReconstructResult(out_dir=Path(out_dir), depth=report, fusion=fusion, metrics=metrics)
