"""Write calibrated images as an MVSNet scene folder: depth ranges, pair list, images and cameras.

Every importer ends here. From what its format knows (sparse points, a bounding box, a depth range
given by the user, or only the cameras) this module derives, per view, a depth range
(:mod:`mvs.importers.depth_range`) and source views scored by baseline angle
(:func:`mvs.view_selection.pair_scores`, on stand-in points from :mod:`mvs.importers.proxy_points`
when there are no sparse points), then writes::

    images/{id:08d}.jpg|png   the images, optionally downscaled (--max-dim), ids in name order
    cams/{id:08d}_cam.txt     their cameras, K matching the written image
    pair.txt                  source views per reference view
    import.json               provenance: source format and folder, id -> source name, how ranges were found

The folder is assembled beside the destination and renamed into place, and loaded with
:func:`mvs.scene.load_scene` before it is, so a finished import is always a valid scene.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from mvs.check import check_shape
from mvs.errors import CameraError, ConfigError, SceneError
from mvs.importers import depth_range
from mvs.importers.calibrated_image import CalibratedImage
from mvs.importers.proxy_points import box_samples, frustum_samples
from mvs.io.cams import DEFAULT_NUM_DEPTH, Camera, scale_intrinsics, validate_camera
from mvs.io.pair import PairList
from mvs.scene import IMAGE_DIR, load_scene
from mvs.scene_writer import staged_scene
from mvs.view_selection import pair_scores, visibility

IMPORT_FILE = "import.json"
JPEG_QUALITY = 95
_COPYABLE = {".jpg": "jpg", ".jpeg": "jpg", ".png": "png"}
_PIL_FORMAT = {"jpg": "JPEG", "png": "PNG"}


@dataclass(frozen=True)
class SceneGeometry:
    """What a source format says about where the scene is; every field may be absent.

    Attributes:
        points: (N, 3) world positions of sparse points.
        visible: (V, N) bool, view v observes point n (required with ``points``).
        box_min: (3,) lower corner of a world bounding box of the scene.
        box_max: (3,) upper corner.
        depth_range: one ``(depth_min, depth_max)`` for every view, given by the user.
    """

    points: np.ndarray | None = None
    visible: np.ndarray | None = None
    box_min: np.ndarray | None = None
    box_max: np.ndarray | None = None
    depth_range: tuple[float, float] | None = None


@dataclass(frozen=True)
class ImportOptions:
    """How to write the scene.

    Attributes:
        max_dim: downscale images whose longer side exceeds this (None: keep the size).
        num_src: source views per reference view in ``pair.txt``.
        margin: relative depth-range margin (None: the default of the range's origin,
            :data:`~mvs.importers.depth_range.POINT_MARGIN` or :data:`~mvs.importers.depth_range.BOX_MARGIN`).
        num_depth: the plane count written on the cameras' depth lines.
        rig_ratio: width of the fallback range around the cameras' convergence point.
        overwrite: replace the destination when it holds an earlier import.
    """

    max_dim: int | None = None
    num_src: int = 10
    margin: float | None = None
    num_depth: int = DEFAULT_NUM_DEPTH
    rig_ratio: float = depth_range.RIG_RATIO
    overwrite: bool = False

    def __post_init__(self) -> None:
        if self.max_dim is not None and self.max_dim < 16:
            raise ConfigError(f"max_dim must be >= 16 pixels, got {self.max_dim}")
        if self.num_src < 1:
            raise ConfigError(f"num_src must be >= 1, got {self.num_src}")
        if self.num_depth < 2:
            raise ConfigError(f"num_depth must be >= 2, got {self.num_depth}")


@dataclass(frozen=True)
class ImportedView:
    """One written view: its id, source name, written image and size, and depth range."""

    id: int
    name: str
    image: str
    width: int
    height: int
    depth_min: float
    depth_max: float


@dataclass(frozen=True)
class ImportResult:
    """What an import wrote.

    Attributes:
        out_dir: the scene folder.
        source_format: ``colmap``, ``middlebury``, ``strecha``...
        source: the folder or file imported.
        depth_source: how the depth ranges were found (``sparse points``, ``bounding box``,
            ``given``, ``camera layout``).
        views: the written views, by id.
        pairs: the pair list written.
        scale: written size / source size of the first view (1.0 without downscaling).
        warnings: things the user should know (e.g. a rough depth range).
        geometry: the scene geometry the import used, rows of ``visible`` by view id (not saved).
    """

    out_dir: Path
    source_format: str
    source: str
    depth_source: str
    views: list[ImportedView]
    pairs: PairList
    scale: float
    warnings: list[str] = field(default_factory=list)
    geometry: SceneGeometry | None = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict:
        """JSON-ready form (also the content of ``import.json``)."""
        return {
            "out_dir": str(self.out_dir),
            "source_format": self.source_format,
            "source": self.source,
            "depth_source": self.depth_source,
            "scale": self.scale,
            "warnings": list(self.warnings),
            "views": [asdict(v) for v in self.views],
            "pairs": {str(ref): [[src, round(score, 4)] for src, score in srcs] for ref, srcs in self.pairs.items()},
        }


def _depth_ranges(
    images: Sequence[CalibratedImage], geometry: SceneGeometry, options: ImportOptions
) -> tuple[list[tuple[float, float]], str, list[str]]:
    """Per view ``(depth_min, depth_max)``, the name of the rule used, and warnings."""
    names = [im.name for im in images]
    if geometry.depth_range is not None:
        dmin, dmax = (float(x) for x in geometry.depth_range)
        if not 0 < dmin < dmax:
            raise ConfigError(f"depth range must satisfy 0 < min < max, got {dmin} {dmax}")
        return [(dmin, dmax)] * len(images), "given", []
    if geometry.box_min is not None and geometry.box_max is not None:
        margin = depth_range.BOX_MARGIN if options.margin is None else options.margin
        ranges = [
            depth_range.range_from_box(im.cam_T_world, geometry.box_min, geometry.box_max, margin=margin, view=im.name)
            for im in images
        ]
        return ranges, "bounding box", []
    if geometry.points is not None and geometry.visible is not None and len(geometry.points):
        check_shape(geometry.visible, f"{len(images)} {len(geometry.points)}", "visible")
        margin = depth_range.POINT_MARGIN if options.margin is None else options.margin
        ranges, warnings = [], []
        for v, im in enumerate(images):
            seen = geometry.points[geometry.visible[v]]
            if len(seen) < depth_range.MIN_POINTS:
                inside = visibility({0: im.camera(1.0, 2.0)}, geometry.points, {0: (im.width, im.height)})[0]
                warnings.append(
                    f"{im.name}: observes only {len(seen)} sparse points; its depth range uses the "
                    f"{int(inside.sum())} points that project into it"
                )
                seen = geometry.points[inside]
            ranges.append(depth_range.range_from_points(im.cam_T_world, seen, margin=margin, view=im.name))
        return ranges, "sparse points", warnings
    center = depth_range.convergence_point(np.stack([im.cam_T_world for im in images]))
    ranges = [
        depth_range.range_from_rig(im.cam_T_world, center, ratio=options.rig_ratio, view=names[v])
        for v, im in enumerate(images)
    ]
    warning = (
        f"no sparse points or bounding box: depth ranges are [z/{options.rig_ratio:g}, z*{options.rig_ratio:g}] "
        "around the point the cameras converge on, a rough guess; pass --bbox or --depth-range for a tight range"
    )
    return ranges, "camera layout", [warning]


def _select_views(
    images: Sequence[CalibratedImage],
    geometry: SceneGeometry,
    ranges: Sequence[tuple[float, float]],
    num_src: int,
) -> PairList:
    """The pair list, scored on the sparse points or on stand-in points (ids = positions in ``images``)."""
    cameras = {v: im.camera(dmin, dmax) for v, (im, (dmin, dmax)) in enumerate(zip(images, ranges, strict=True))}
    sizes = {v: (im.width, im.height) for v, im in enumerate(images)}
    if geometry.points is not None and geometry.visible is not None and len(geometry.points):
        points, visible = geometry.points, {v: geometry.visible[v] for v in range(len(images))}
    else:
        if geometry.box_min is not None and geometry.box_max is not None:
            points = box_samples(geometry.box_min, geometry.box_max)
        else:
            points = frustum_samples(images, ranges)
        visible = None  # in front of the camera and inside the image
    pairs = pair_scores(cameras, points, visible=visible, num_src=num_src, image_sizes=sizes)
    alone = [images[ref].name for ref, srcs in pairs.items() if not srcs]
    if alone:
        raise SceneError(
            f"image(s) {', '.join(alone[:10])} share no scene points with any other image, so they have no "
            "source views; remove them or check their cameras"
        )
    return pairs


def resized_size(width: int, height: int, max_dim: int | None) -> tuple[int, int]:
    """``(W', H')`` with the longer side at most ``max_dim`` (never upscaled), aspect kept to the pixel.

    >>> resized_size(3072, 2048, 1024)
    (1024, 683)
    >>> resized_size(640, 480, 1024)
    (640, 480)
    """
    longest = max(width, height)
    if max_dim is None or longest <= max_dim:
        return width, height
    scale = max_dim / longest
    return max(1, round(width * scale)), max(1, round(height * scale))


def _write_image(image: CalibratedImage, dst_stem: Path, max_dim: int | None) -> tuple[Path, np.ndarray, int, int]:
    """Copy or convert one image to ``dst_stem.jpg|png``; returns its path, K and size."""
    width, height = resized_size(image.width, image.height, max_dim)
    ext = _COPYABLE.get(image.path.suffix.lower(), "png")
    dst = dst_stem.with_suffix("." + ext)
    if (width, height) == (image.width, image.height) and image.path.suffix.lower() in _COPYABLE:
        shutil.copyfile(image.path, dst)
        return dst, image.K, width, height
    try:
        with Image.open(image.path) as im:
            if (width, height) != (image.width, image.height):
                # JPEG only: decode at 1/2, 1/4 or 1/8 scale (never below the target size); the
                # exact resize below does the rest, and K follows the final size.
                im.draft("RGB", (width, height))
            im.load()
            rgb = im.convert("RGB") if im.mode not in ("RGB", "L") else im.copy()
    except (OSError, SyntaxError, ValueError) as exc:
        raise SceneError(f"{image.path}: cannot decode image ({exc})") from exc
    if (width, height) != (image.width, image.height):
        rgb = rgb.resize((width, height), resample=Image.Resampling.LANCZOS)
    save_args = {"quality": JPEG_QUALITY} if ext == "jpg" else {}
    rgb.save(dst, format=_PIL_FORMAT[ext], **save_args)
    K = scale_intrinsics(image.K, width / image.width, height / image.height)
    return dst, K, width, height


def _prepare_destination(out_dir: Path, overwrite: bool) -> None:
    """Refuse a destination that holds anything but an earlier import (which ``overwrite`` allows)."""
    if not out_dir.exists():
        return
    if not out_dir.is_dir():
        raise SceneError(f"{out_dir}: destination exists and is not a folder")
    entries = list(out_dir.iterdir())
    if not entries:
        return
    earlier_import = (out_dir / IMPORT_FILE).is_file()
    if not earlier_import:
        raise SceneError(
            f"{out_dir}: destination is not empty and holds no {IMPORT_FILE} (not an earlier import); "
            "choose an empty or new folder"
        )
    if not overwrite:
        raise SceneError(f"{out_dir}: destination holds an earlier import; pass --force to replace it")


def write_imported_scene(
    images: Sequence[CalibratedImage],
    geometry: SceneGeometry,
    out_dir: str | os.PathLike,
    options: ImportOptions,
    *,
    source_format: str,
    source: str,
) -> ImportResult:
    """Write ``images`` as an MVSNet scene in ``out_dir`` (ids follow the order of ``images``).

    Args:
        images: the calibrated images, at least two, with distinct names.
        geometry: what is known about the scene's extent (see :class:`SceneGeometry`).
        out_dir: the destination; new, empty, or an earlier import with ``options.overwrite``.
        options: size, pair and range options.
        source_format: short name of the format, recorded in ``import.json``.
        source: the imported path, recorded in ``import.json``.

    Raises:
        SceneError: too few images, duplicate names, a view without sources, a bad destination,
            or a written scene that :func:`mvs.scene.load_scene` refuses.
        CameraError: a camera that cannot get a depth range.
        ConfigError: bad options.
    """
    out_dir = Path(out_dir)
    if len(images) < 2:
        raise SceneError(f"{source}: found {len(images)} calibrated image(s); at least 2 are needed")
    names = [im.name for im in images]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise SceneError(f"{source}: image name(s) {', '.join(duplicates[:10])} appear more than once")
    _prepare_destination(out_dir, options.overwrite)

    ranges, depth_source, warnings = _depth_ranges(images, geometry, options)
    pairs = _select_views(images, geometry, ranges, options.num_src)

    with staged_scene(out_dir, replace="folder") as scene:
        views = []
        for view_id, (image, (dmin, dmax)) in enumerate(zip(images, ranges, strict=True)):
            dst, K, width, height = _write_image(image, scene.image_stem(view_id), options.max_dim)
            camera = Camera(K=K, cam_T_world=image.cam_T_world, depth_min=dmin, depth_max=dmax)
            try:
                validate_camera(camera, f"{image.name} (view {view_id})")
            except CameraError as exc:
                raise CameraError(f"{source}: {exc}") from None
            scene.write_camera(view_id, camera, options.num_depth)
            views.append(ImportedView(view_id, image.name, f"{IMAGE_DIR}/{dst.name}", width, height, dmin, dmax))
        scene.write_pairs(pairs)
        result = ImportResult(
            out_dir=out_dir,
            source_format=source_format,
            source=source,
            depth_source=depth_source,
            views=views,
            pairs=pairs,
            scale=views[0].width / images[0].width,
            warnings=warnings,
            geometry=geometry,
        )
        (scene.root / IMPORT_FILE).write_text(json.dumps(result.to_dict(), indent=2) + "\n")
        load_scene(scene.root)
    return result
