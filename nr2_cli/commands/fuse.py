"""``nr2 fuse``: fuse existing depth (and confidence) maps of a scene into a point cloud, with metrics."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import typer

from api_schemas.metrics import ReconstructionMetrics
from mvs.fusion import FusionParams, FusionReport, fuse_depth_dir
from mvs.io.layout import METRICS_FILE
from mvs.metrics import PointMetricParams, compute_metrics
from mvs.scene import load_scene
from nr2_cli.output import emit_json, info, result


def fuse_cmd(
    scene: Path = typer.Argument(..., help="Scene folder in the MVSNet layout (images/, cams/, pair.txt)."),
    depths_dir: Path = typer.Argument(
        ..., help="Folder with depths/{id:08d}.pfm and, optionally, confidence/ and cams/ (e.g. an nr2 output)."
    ),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder for points.ply and metrics.json."),
    fusion: str = typer.Option("nr2", "--fusion", help="Fusion mode: nr2, d2hc or fixed."),
    num_src: int = typer.Option(10, help="Source views checked per reference view."),
    prob: float | None = typer.Option(
        None, "--prob", help="Probability threshold of the d2hc / fixed modes (default 0.35 / 0.8)."
    ),
    voxel_size: float | None = typer.Option(None, help="Average the points per voxel of this size (scene units)."),
    normals: bool = typer.Option(False, "--normals", help="Estimate normals and write them to the PLY file."),
    device: str = typer.Option("auto", help="auto, cpu, cuda, cuda:N."),
    tau: float | None = typer.Option(
        None, help="Distance of precision / recall against gt_points.ply (default 0.5 % of its bounding box)."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print metrics.json's content as JSON."),
) -> None:
    """Fuse depth maps with the nr2 (dynamic), d2hc or fixed (MVSNet) filter; write points.ply and metrics.json."""
    params = FusionParams(mode=fusion, num_src=num_src, voxel_size=voxel_size, normals=normals, device=device)
    if prob is not None:
        params = replace(params, **{"fixed_prob" if fusion == "fixed" else "d2hc_prob": prob})
        if fusion == "nr2":
            info("note: --prob is ignored in the nr2 mode, whose threshold depends on the consistent views")
    loaded = load_scene(scene)
    report = fuse_depth_dir(loaded, depths_dir, out, params)
    metrics = compute_metrics(loaded, out, report, depth_dir=depths_dir, point_params=PointMetricParams(tau=tau))
    if as_json:
        emit_json(metrics.model_dump(mode="json"))
        return
    print_summary(metrics, report, out)


def print_summary(metrics: ReconstructionMetrics, report: FusionReport, out: Path) -> None:
    """The human-readable lines about a fusion and its metrics (also used by ``nr2 reconstruct``)."""
    for view in metrics.views:
        if view.kept_share is not None:
            result(f"view {view.id:4d}  kept {100 * view.kept_share:6.2f} %  confidence {view.mean_confidence:.3f}")
    if report.missing:
        info(f"{len(report.missing)} view(s) without a depth map left out: {report.missing}")
    result(f"{report.points} points in {report.seconds:.2f} s ({report.params.mode}): {report.ply_path}")
    if metrics.depth is not None and metrics.depth.abs_rel is not None:
        d = metrics.depth
        result(
            f"depth: abs rel {100 * d.abs_rel:.2f} %, within 1/2/5 %: "
            f"{100 * d.within_1pct:.1f} / {100 * d.within_2pct:.1f} / {100 * d.within_5pct:.1f} %"
        )
    if metrics.points is not None:
        p = metrics.points
        accuracy = "-" if p.accuracy is None else f"{p.accuracy:.4g}"
        result(
            f"points (tau {p.tau:.4g}): precision {100 * p.precision:.2f} %, recall {100 * p.recall:.2f} %, "
            f"F {100 * p.fscore:.2f} %; accuracy {accuracy}, completeness {p.completeness:.4g}"
        )
    result(f"metrics: {out / METRICS_FILE}")


def register(app: typer.Typer) -> None:
    app.command("fuse")(fuse_cmd)
