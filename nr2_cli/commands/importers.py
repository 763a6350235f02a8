"""``nr2 import colmap|middlebury|strecha|images|7scenes SRC --out DIR``: convert photo sets to MVSNet scenes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer

from mvs.importers.colmap import import_colmap
from mvs.importers.images import import_images
from mvs.importers.montage import write_montage
from mvs.importers.projection_sets import import_projection_set
from mvs.importers.scene_writer import ImportOptions, ImportResult
from mvs.importers.sevenscenes import import_7scenes
from mvs.importers.strecha import import_strecha
from mvs.io.cams import DEFAULT_NUM_DEPTH
from mvs.params import SFM_MATCHER, SFM_MAX_DIM, SFM_REFINE_PRINCIPAL_POINT
from mvs.sfm.options import CAMERA_MODELS, SfmOptions
from mvs.sfm.reconstruct import SfmProgress
from nr2_cli.output import emit_json, info, result

import_app = typer.Typer(
    help="Convert calibrated photo sets from other tools into MVSNet scene folders (images/, cams/, pair.txt).",
    no_args_is_help=True,
)

OUT = typer.Option(..., "--out", "-o", help="Scene folder to write (new, empty, or an earlier import with --force).")
IMAGES = typer.Option(None, "--images", help="Image folder, when not found next to the cameras.")
MAX_DIM = typer.Option(None, "--max-dim", help="Downscale images whose longer side exceeds this (K follows).")
NUM_SRC = typer.Option(10, "--num-src", help="Source views per reference view in pair.txt.")
MARGIN = typer.Option(
    None, "--margin", help="Relative depth-range margin (default 0.25 around point percentiles, 0.02 around a box)."
)
BBOX = typer.Option(
    None,
    "--bbox",
    metavar="XMIN YMIN ZMIN XMAX YMAX ZMAX",
    help="World bounding box: depth ranges from its corners.",
)
DEPTH_RANGE = typer.Option(
    None, "--depth-range", metavar="MIN MAX", help="One depth range for every view, e.g. --depth-range 4 15."
)
NUM_DEPTH = typer.Option(DEFAULT_NUM_DEPTH, "--num-depth", help="Plane count written on the cameras' depth lines.")
FORCE = typer.Option(False, "--force", help="Replace the destination when it holds an earlier import.")
JSON = typer.Option(False, "--json", help="Print the import summary as JSON.")
MONTAGE = typer.Option(
    None,
    "--montage",
    help="Also write a picture (PNG, or JPEG for .jpg) of the first views with the sparse points, the box "
    "or epipolar lines projected through the written cameras (a check that they are right).",
)

Box6 = tuple[float, float, float, float, float, float]


def _box(bbox: Box6 | None) -> tuple[np.ndarray, np.ndarray] | None:
    if bbox is None:
        return None
    lo, hi = np.asarray(bbox[:3], np.float64), np.asarray(bbox[3:], np.float64)
    if np.any(lo >= hi):
        raise typer.BadParameter(f"--bbox needs XMIN YMIN ZMIN XMAX YMAX ZMAX with min < max, got {list(bbox)}")
    return lo, hi


def _options(max_dim: int | None, num_src: int, margin: float | None, num_depth: int, force: bool) -> ImportOptions:
    return ImportOptions(max_dim=max_dim, num_src=num_src, margin=margin, num_depth=num_depth, overwrite=force)


def _report(summary: ImportResult, as_json: bool, montage: Path | None) -> None:
    for warning in summary.warnings:
        info(f"warning: {warning}")
    if montage is not None:
        overlay = write_montage(summary, montage)
        info(f"montage ({overlay} overlay) written to {montage}")
    if as_json:
        emit_json(summary.to_dict())
        return
    result(f"{'id':>4}  {'name':<28} {'size':>11}  {'depth min':>10}  {'depth max':>10}  sources")
    for view in summary.views:
        sources = " ".join(str(src) for src, _ in summary.pairs.get(view.id, [])[:5])
        size = f"{view.width}x{view.height}"
        result(
            f"{view.id:4d}  {view.name[:28]:<28} {size:>11}  {view.depth_min:10.4g}  {view.depth_max:10.4g}  {sources}"
        )
    result(
        f"imported {len(summary.views)} views from {summary.source} ({summary.source_format}); "
        f"depth ranges from {summary.depth_source}"
    )
    result(f"scene written to {summary.out_dir}")


@import_app.command("colmap")
def colmap_cmd(
    src: Path = typer.Argument(..., help="COLMAP undistorted workspace (images/ + sparse/) or a sparse model folder."),
    out: Path = OUT,
    images: Path | None = IMAGES,
    max_dim: int | None = MAX_DIM,
    num_src: int = NUM_SRC,
    margin: float | None = MARGIN,
    bbox: Box6 | None = BBOX,
    depth_range: tuple[float, float] | None = DEPTH_RANGE,
    num_depth: int = NUM_DEPTH,
    force: bool = FORCE,
    montage: Path | None = MONTAGE,
    as_json: bool = JSON,
) -> None:
    """Import a COLMAP sparse model (text or binary) with undistorted images.

    Depth ranges: 1st/99th percentiles of the sparse points each image sees, widened by --margin.
    """
    summary = import_colmap(
        src,
        out,
        _options(max_dim, num_src, margin, num_depth, force),
        image_dir=images,
        box=_box(bbox),
        depth_range=depth_range,
    )
    _report(summary, as_json, montage)


@import_app.command("middlebury")
def middlebury_cmd(
    src: Path = typer.Argument(..., help="A *_par.txt projection set, or the folder holding one."),
    out: Path = OUT,
    images: Path | None = IMAGES,
    max_dim: int | None = MAX_DIM,
    num_src: int = NUM_SRC,
    margin: float | None = MARGIN,
    bbox: Box6 | None = BBOX,
    depth_range: tuple[float, float] | None = DEPTH_RANGE,
    readme: Path | None = typer.Option(
        None, "--readme", help="Text holding the bounding box (default: README.txt beside the set file)."
    ),
    num_depth: int = NUM_DEPTH,
    force: bool = FORCE,
    montage: Path | None = MONTAGE,
    as_json: bool = JSON,
) -> None:
    """Import a projection-matrix set such as Middlebury's *_par.txt (K, R, t or P per image).

    Depth ranges: from --depth-range, else --bbox, else the bounding box in the data set's README.txt.
    """
    summary = import_projection_set(
        src,
        out,
        _options(max_dim, num_src, margin, num_depth, force),
        image_dir=images,
        box=_box(bbox),
        depth_range=depth_range,
        readme=readme,
    )
    _report(summary, as_json, montage)


@import_app.command("strecha")
def strecha_cmd(
    src: Path = typer.Argument(..., help="Folder with *.camera files (e.g. gt_dense_cameras/) and images/."),
    out: Path = OUT,
    images: Path | None = IMAGES,
    max_dim: int | None = MAX_DIM,
    num_src: int = NUM_SRC,
    margin: float | None = MARGIN,
    bbox: Box6 | None = BBOX,
    depth_range: tuple[float, float] | None = DEPTH_RANGE,
    num_depth: int = NUM_DEPTH,
    force: bool = FORCE,
    montage: Path | None = MONTAGE,
    as_json: bool = JSON,
) -> None:
    """Import Strecha-style .camera files (K, distortion, camera-to-world R, centre C, size).

    The format has no points: give --depth-range or --bbox for a tight range (otherwise a wide guess).
    """
    summary = import_strecha(
        src,
        out,
        _options(max_dim, num_src, margin, num_depth, force),
        image_dir=images,
        box=_box(bbox),
        depth_range=depth_range,
    )
    _report(summary, as_json, montage)


@import_app.command("images")
def images_cmd(
    src: Path = typer.Argument(..., help="Folder of JPEG/PNG photos of one scene (no cameras needed)."),
    out: Path = OUT,
    max_dim: int | None = typer.Option(
        SFM_MAX_DIM.default, "--max-dim", help="Longest side for feature extraction and for the undistorted images."
    ),
    matcher: str = typer.Option(
        SFM_MATCHER.default, "--matcher", help="exhaustive (every pair, unordered photos) or sequential (name order)."
    ),
    overlap: int = typer.Option(10, "--overlap", help="Sequential matching: photos ahead each photo is matched with."),
    camera_model: str = typer.Option(
        "SIMPLE_RADIAL", "--camera-model", help=f"COLMAP camera model to refine: {', '.join(CAMERA_MODELS)}."
    ),
    camera_mode: str = typer.Option(
        "auto",
        "--camera-mode",
        help="single (one camera for all), per-image, or auto (single when sizes and EXIF agree).",
    ),
    refine_principal_point: bool = typer.Option(
        SFM_REFINE_PRINCIPAL_POINT.default,
        "--refine-principal-point",
        help="Let bundle adjustment move the principal point (for many well-spread photos from one camera).",
    ),
    num_src: int = NUM_SRC,
    margin: float | None = MARGIN,
    num_depth: int = NUM_DEPTH,
    force: bool = FORCE,
    montage: Path | None = MONTAGE,
    as_json: bool = JSON,
) -> None:
    """Recover cameras for plain photos with structure from motion (pycolmap), then import them.

    Features, matching, incremental mapping and undistortion to a pinhole camera; depth ranges from the
    1st/99th percentiles of the sparse points each view sees (widened by --margin); pair.txt from shared
    points. The sparse model stays in SCENE/sparse (readable by `nr2 import colmap`), the per-photo report
    in SCENE/sfm.json. EXIF focal lengths are the starting values when the photos have them.
    """
    sfm = SfmOptions(
        max_dim=max_dim,
        matcher=matcher,
        overlap=overlap,
        camera_model=camera_model,
        camera_mode=camera_mode,
        refine_principal_point=refine_principal_point,
    )

    def progress(event: SfmProgress) -> None:
        if event.step != "features" or event.done in (1, event.total) or event.done % 10 == 0:
            info(event.message)

    summary, sfm_result = import_images(
        src, out, _options(None, num_src, margin, num_depth, force), sfm, progress=progress
    )
    if not as_json:
        steps = ", ".join(f"{k} {v:.1f} s" for k, v in sfm_result.seconds.items())
        result(
            f"structure from motion: {len(sfm_result.registered)} of {len(sfm_result.photos)} photos registered, "
            f"{sfm_result.points} points, reprojection error {sfm_result.reprojection_error:.2f} px ({steps})"
        )
    _report(summary, as_json, montage)


@import_app.command("7scenes")
def sevenscenes_cmd(
    src: Path = typer.Argument(..., help="Folder of 7-Scenes frames (frame-NNNNNN.color/depth/pose, intrinsics)."),
    out: Path = OUT,
    max_dim: int | None = MAX_DIM,
    num_src: int = NUM_SRC,
    margin: float | None = typer.Option(None, "--margin", help="Relative depth-range margin (default 0.25)."),
    start: int = typer.Option(0, "--start", help="First frame number."),
    stop: int | None = typer.Option(None, "--stop", help="Frame numbers below this (default: all)."),
    every: int = typer.Option(1, "--every", help="Every how many frame numbers a frame is imported."),
    gt_every: int = typer.Option(1, "--gt-every", help="Ground truth for every N-th imported view (the references)."),
    num_depth: int = NUM_DEPTH,
    force: bool = FORCE,
    montage: Path | None = MONTAGE,
    as_json: bool = JSON,
) -> None:
    """Import 7-Scenes RGB-D frames as a scene with gt_depths/ (sensor depth) for `nr2 evaluate`.

    Depth ranges: 1st/99th percentiles of the measured depth each frame sees, widened by --margin.
    """
    summary = import_7scenes(src, out, _options(max_dim, num_src, margin, num_depth, force),
                             start=start, stop=stop, every=every, gt_every=gt_every)
    _report(summary, as_json, montage)


def register(app: typer.Typer) -> None:
    """Add the ``import`` command group."""
    app.add_typer(import_app, name="import")
