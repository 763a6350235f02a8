"""``nr2 reconstruct``: depth maps (and, when fusion is available, the point cloud) of a scene."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from mvs.params import (
    CONFIDENCE,
    CONFIDENCE_RADIUS,
    DEVICE,
    FIXED_MIN_VIEWS,
    FIXED_PROB,
    FIXED_REL_DEPTH,
    FIXED_REPROJ_PX,
    FUSION,
    MAX_DIM,
    NUM_DEPTH,
    NUM_SRC,
    PRECISION,
    REFINE_RADIUS,
    SMOOTHING,
    SMOOTHING_KEEP_CONFIDENCE,
    SMOOTHING_LAMBDA,
    SMOOTHING_MIN_CONFIDENCE,
    SMOOTHING_SIGMA,
    Param,
    ReconstructParams,
)
from nr2_cli.output import emit_json, info, result, stderr


def _parse_views(text: str | None) -> tuple[int, ...] | None:
    if text is None:
        return None
    try:
        return tuple(int(t) for t in text.replace(" ", "").split(",") if t)
    except ValueError:
        raise typer.BadParameter(f"--views must be comma-separated integers, got {text!r}") from None


def _option(spec: Param) -> Any:
    """A typer option with the default and the meaning of an engine parameter (:mod:`mvs.params`)."""
    choices = f" One of: {', '.join(spec.choices)}." if spec.choices else ""
    return typer.Option(spec.default, help=spec.doc + choices)


def reconstruct_cmd(
    scene: Path = typer.Argument(..., help="Scene folder in the MVSNet layout (images/, cams/, pair.txt)."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder."),
    checkpoint: Path | None = typer.Option(None, help="NR2-Net checkpoint (default: the shipped model)."),
    num_depth: int = _option(NUM_DEPTH),
    max_dim: int = _option(MAX_DIM),
    views: str | None = typer.Option(None, help="Reference views to compute, e.g. 0,3,5 (default: all)."),
    num_src: int = _option(NUM_SRC),
    fusion: str = _option(FUSION),
    fixed_rel_depth: float = _option(FIXED_REL_DEPTH),
    fixed_reproj_px: float = _option(FIXED_REPROJ_PX),
    fixed_min_views: int = _option(FIXED_MIN_VIEWS),
    fixed_prob: float = _option(FIXED_PROB),
    precision: str = _option(PRECISION),
    device: str = _option(DEVICE),
    confidence: str = _option(CONFIDENCE),
    confidence_radius: int = _option(CONFIDENCE_RADIUS),
    refine_radius: int = _option(REFINE_RADIUS),
    smoothing: str = _option(SMOOTHING),
    smoothing_lambda: float = _option(SMOOTHING_LAMBDA),
    smoothing_sigma: float = _option(SMOOTHING_SIGMA),
    smoothing_min_confidence: float = _option(SMOOTHING_MIN_CONFIDENCE),
    smoothing_keep_confidence: float = _option(SMOOTHING_KEEP_CONFIDENCE),
    no_skip: bool = typer.Option(False, "--no-skip", help="Recompute views whose outputs already exist."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Estimate a depth and a confidence map per view with NR2-Net, then fuse them into a point cloud."""
    from mvs.pipeline import ProgressEvent, reconstruct
    from nr2_cli.commands.fuse import print_summary

    params = ReconstructParams(
        num_depth=num_depth,
        max_dim=max_dim,
        views=_parse_views(views),
        num_src=num_src,
        fusion=fusion,
        fixed_rel_depth=fixed_rel_depth,
        fixed_reproj_px=fixed_reproj_px,
        fixed_min_views=fixed_min_views,
        fixed_prob=fixed_prob,
        precision=precision,
        device=device,
        confidence=confidence,
        confidence_radius=confidence_radius,
        refine_radius=refine_radius,
        smoothing=smoothing,
        smoothing_lambda=smoothing_lambda,
        smoothing_sigma=smoothing_sigma,
        smoothing_min_confidence=smoothing_min_confidence,
        smoothing_keep_confidence=smoothing_keep_confidence,
    )
    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[last]}"),
        TimeElapsedColumn(),
        console=stderr,
        transient=False,
    ) as bar:
        task = bar.add_task("depth", total=None, last="")

        def on_progress(event: ProgressEvent) -> None:
            if event.stage == "depth":
                last = f"view {event.view_id}: {event.view_seconds:.2f} s/view" if event.view_seconds else ""
                bar.update(task, total=event.views_total, completed=event.views_done, last=last)
            elif event.stage in ("fusion", "metrics"):
                bar.update(task, description=event.stage, last=event.message)

        summary = reconstruct(
            scene, out, params, checkpoint=checkpoint, progress=on_progress, skip_existing=not no_skip
        )
    if as_json:
        emit_json(summary.to_dict())
        return
    for view_id, seconds in sorted(summary.depth.view_seconds.items()):
        result(f"view {view_id:4d}  {seconds:7.2f} s")
    n = len(summary.depth.view_seconds)
    if n:
        result(f"{summary.depth.seconds / n:.2f} s per view over {n} view(s) "
               f"({summary.depth.device}, {summary.depth.precision})")
    if summary.depth.skipped:
        info(f"skipped {len(summary.depth.skipped)} view(s) already done: {summary.depth.skipped}")
    print_summary(summary.metrics, summary.fusion, out)
    result(f"point cloud: {summary.fusion.ply_path}")
    for warning in summary.metrics.warnings:  # loud: an empty cloud is not a success to shrug at
        info(f"[bold red]WARNING[/]: {escape(warning)}")


def register(app: typer.Typer) -> None:
    app.command("reconstruct")(reconstruct_cmd)
