"""Structure from motion with pycolmap: features, matching, incremental mapping, undistortion.

Nothing here matches features or adjusts bundles by hand: every step is COLMAP's, through pycolmap.
This module runs the steps in order in a work folder, reports progress after every photo
(features), after matching and after every newly registered photo (mapping), reads back from
COLMAP's database what each photo contributed (features, verified pairs) and which part of the
model it ended in, and undistorts the largest part to pinhole images:

    WORK/database.db         features and verified matches
    WORK/sparse/0, 1, ...    the models the mapper made (more than one when the photos split)
    WORK/dense/images/       the photos of the largest model, undistorted (longer side <= max_dim)
    WORK/dense/sparse/       that model with PINHOLE cameras, for :func:`mvs.importers.colmap.import_colmap`

Convention: COLMAP's (``cam_from_world`` is world -> camera; pixel origin at the corner of the
top-left pixel), converted to the engine's by the COLMAP importer.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mvs.errors import ConfigError, SfmError
from mvs.sfm.options import SfmOptions
from mvs.sfm.photos import Photo, list_photos

if TYPE_CHECKING:
    import pycolmap

INSTALL_HINT = "structure from motion needs pycolmap: pip install 'nr2[sfm]' (or pip install pycolmap==4.2.1)"
STEPS = ("features", "matching", "mapping", "undistortion")


@dataclass(frozen=True)
class SfmProgress:
    """One progress report: the step (one of :data:`STEPS`), how much of it is done, and a line for people."""

    step: str
    done: int
    total: int
    message: str
    verified_pairs: int | None = None
    from_callback: bool = False
    """True when reported from inside COLMAP's mapper (a callback must not raise there)."""

    @property
    def fraction(self) -> float:
        """Share of the whole run done, counting features, matching and mapping as equal thirds."""
        index = STEPS.index(self.step)
        within = self.done / self.total if self.total else 0.0
        return min(1.0, (min(index, 3) + within) / 3.0)


Progress = Callable[[SfmProgress], None]


@dataclass(frozen=True)
class PhotoStatus:
    """What structure from motion made of one photo.

    Attributes:
        name: the file name.
        features: SIFT features found.
        matched_photos: other photos it shares geometrically verified matches with.
        part: index in :attr:`SfmResult.parts` of the model it registered in, None if in none.
    """

    name: str
    features: int
    matched_photos: int
    part: int | None


@dataclass
class SfmResult:
    """The outcome of :func:`run_sfm`.

    Attributes:
        photo_dir: the folder of the photos.
        photos: one status per photo, in name order.
        parts: names of the registered photos of each model, largest model first.
        camera_mode: ``single`` or ``per-image``.
        exif_focal: names of the photos whose EXIF focal length was the mapper's starting value.
        points: sparse points of the largest model.
        reprojection_error: its mean reprojection error in pixels.
        seconds: wall time of each step.
        model_dir: the largest model as the mapper left it (distorted cameras).
        dense_dir: the undistorted workspace (``images/`` + ``sparse/``), None until undistorted.
        warnings: what the user should know about an incomplete result (:mod:`mvs.sfm.diagnosis`).
    """

    photo_dir: Path
    photos: list[PhotoStatus]
    parts: list[list[str]]
    camera_mode: str
    exif_focal: list[str]
    points: int = 0
    reprojection_error: float = 0.0
    seconds: dict[str, float] = field(default_factory=dict)
    model_dir: Path | None = None
    dense_dir: Path | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def registered(self) -> list[str]:
        """Names of the photos in the largest model."""
        return list(self.parts[0]) if self.parts else []

    @property
    def unregistered(self) -> list[str]:
        """Names of the photos in no model."""
        return [p.name for p in self.photos if p.part is None]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (``sfm.json`` of an imported scene)."""
        return {
            "photos": len(self.photos),
            "registered": len(self.registered),
            "unregistered": self.unregistered,
            "parts": [len(p) for p in self.parts],
            "dropped_parts": [list(p) for p in self.parts[1:]],
            "camera_mode": self.camera_mode,
            "exif_focal": list(self.exif_focal),
            "points": self.points,
            "reprojection_error_px": round(self.reprojection_error, 4),
            "seconds": {k: round(v, 3) for k, v in self.seconds.items()},
            "warnings": list(self.warnings),
            "per_photo": [
                {"name": p.name, "features": p.features, "matched_photos": p.matched_photos, "part": p.part}
                for p in self.photos
            ],
        }


def _pycolmap() -> Any:
    try:
        import pycolmap
    except ImportError:
        raise SfmError(INSTALL_HINT) from None
    pycolmap.logging.minloglevel = 2  # COLMAP's INFO lines would flood a worker's log; errors still show
    return pycolmap


def choose_camera_mode(photos: list[Photo], requested: str) -> str:
    """``single`` or ``per-image`` for these photos.

    ``auto`` shares one camera when every photo has the same size and the same EXIF focal length
    (or none recorded), as a set from one camera at one zoom usually is.

    Raises:
        ConfigError: ``single`` requested for photos of different sizes.
    """
    sizes = {(p.width, p.height) for p in photos}
    if requested == "single" and len(sizes) > 1:
        raise ConfigError(
            f"camera mode 'single' needs photos of one size; these have {len(sizes)} sizes "
            f"({', '.join(f'{w}x{h}' for w, h in sorted(sizes)[:5])}): use --camera-mode per-image"
        )
    if requested != "auto":
        return requested
    focals = {None if p.exif_focal_px is None else round(p.exif_focal_px, 1) for p in photos}
    return "single" if len(sizes) == 1 and len(focals) == 1 else "per-image"


def _extract(pc: Any, db: Path, photos: list[Photo], mode: str, options: SfmOptions, progress: Progress) -> None:
    """Import the photos into the database (cameras from EXIF when present), then SIFT photo by photo."""
    reader = pc.ImageReaderOptions()
    reader.camera_model = options.camera_model
    camera_mode = pc.CameraMode.SINGLE if mode == "single" else pc.CameraMode.PER_IMAGE
    root = photos[0].path.parent
    names = [p.name for p in photos]
    pc.Database.open(db).close()  # creates the empty database import_images expects
    pc.import_images(db, root, camera_mode=camera_mode, image_names=names, options=reader)
    extraction = pc.FeatureExtractionOptions()
    extraction.max_image_size = options.max_dim or -1
    extraction.num_threads = options.num_threads
    extraction.sift.max_num_features = options.max_features
    for k, name in enumerate(names):
        pc.extract_features(
            db,
            root,
            image_names=[name],
            camera_mode=camera_mode,
            reader_options=reader,
            extraction_options=extraction,
            device=pc.Device.cpu,
        )
        progress(SfmProgress("features", k + 1, len(names), f"features: {k + 1} of {len(names)} photos ({name})"))


def _match(pc: Any, db: Path, count: int, options: SfmOptions, progress: Progress) -> None:
    matching = pc.FeatureMatchingOptions()
    matching.num_threads = options.num_threads
    if options.matcher == "sequential":
        pairs = sum(min(options.overlap, count - 1 - k) for k in range(count))
        progress(SfmProgress("matching", 0, 1, f"matching: each photo with the next {options.overlap} ({pairs} pairs)"))
        pairing = pc.SequentialPairingOptions()
        pairing.overlap = options.overlap
        pairing.quadratic_overlap = False
        pc.match_sequential(db, matching_options=matching, pairing_options=pairing, device=pc.Device.cpu)
    else:
        pairs = count * (count - 1) // 2
        progress(SfmProgress("matching", 0, 1, f"matching: every pair of {count} photos ({pairs} pairs)"))
        pc.match_exhaustive(db, matching_options=matching, device=pc.Device.cpu)


def _database_counts(pc: Any, db: Path) -> tuple[dict[str, int], dict[str, int], dict[str, bool]]:
    """Per photo name: features, photos it has verified matches with, and whether its camera had an EXIF focal."""
    with pc.Database.open(db) as database:
        images = database.read_all_images()
        by_id = {im.image_id: im.name for im in images}
        features = {im.name: database.num_keypoints_for_image(im.image_id) for im in images}
        cameras = {cam.camera_id: cam for cam in database.read_all_cameras()}
        exif = {im.name: bool(cameras[im.camera_id].has_prior_focal_length) for im in images}
        pair_ids, geometries = database.read_two_view_geometries()
    partners: dict[str, set[str]] = {name: set() for name in features}
    for pair_id, geometry in zip(pair_ids, geometries, strict=True):
        if len(geometry.inlier_matches) == 0:
            continue
        id2 = pair_id % 2147483647
        id1 = (pair_id - id2) // 2147483647
        a, b = by_id.get(int(id1)), by_id.get(int(id2))
        if a is not None and b is not None:
            partners[a].add(b)
            partners[b].add(a)
    return features, {name: len(p) for name, p in partners.items()}, exif


def _map(pc: Any, db: Path, root: Path, out: Path, count: int, options: SfmOptions, progress: Progress) -> dict:
    pipeline = pc.IncrementalPipelineOptions()
    pipeline.min_model_size = options.min_registered
    pipeline.num_threads = options.num_threads
    pipeline.random_seed = options.seed
    pipeline.mapper.random_seed = options.seed
    pipeline.extract_colors = True
    pipeline.ba_refine_principal_point = options.refine_principal_point
    registered = [0]

    def on_pair() -> None:
        registered[0] += 2
        progress(
            SfmProgress(
                "mapping", min(registered[0], count), count, "mapping: initial pair registered", from_callback=True
            )
        )

    def on_image() -> None:
        registered[0] += 1
        done = min(registered[0], count)
        progress(
            SfmProgress("mapping", done, count, f"mapping: {done} of {count} photos registered", from_callback=True)
        )

    progress(SfmProgress("mapping", 0, count, f"mapping: {count} photos"))
    out.mkdir(parents=True, exist_ok=True)
    return pc.incremental_mapping(
        db, root, out, options=pipeline, initial_image_pair_callback=on_pair, next_image_callback=on_image
    )


def run_sfm(
    photo_dir: str | Path, work_dir: str | Path, options: SfmOptions | None = None, progress: Progress | None = None
) -> SfmResult:
    """Recover cameras for the photos of ``photo_dir`` and undistort the largest model.

    Args:
        photo_dir: a folder of JPEG/PNG photos (or a folder whose ``images/`` holds them).
        work_dir: an empty or new folder for COLMAP's database and models (see the module doc).
        options: the run's settings (defaults when None).
        progress: called after each photo's features, after matching, after each registered photo.

    Raises:
        SfmError: pycolmap missing; too few photos, or too few registered (from :func:`mvs.sfm.diagnosis.diagnose`).
        ConfigError: bad options.
    """
    from mvs.sfm.diagnosis import diagnose

    options = options or SfmOptions()
    report = progress or (lambda _: None)
    pc = _pycolmap()
    photos = list_photos(photo_dir)
    root = photos[0].path.parent
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    db = work / "database.db"
    if db.exists():
        db.unlink()
    mode = choose_camera_mode(photos, options.camera_mode)
    seconds: dict[str, float] = {}

    start = time.perf_counter()
    _extract(pc, db, photos, mode, options, report)
    seconds["features"] = time.perf_counter() - start
    start = time.perf_counter()
    _match(pc, db, len(photos), options, report)
    features, matched, exif = _database_counts(pc, db)
    verified = sum(matched.values()) // 2
    report(SfmProgress("matching", 1, 1, f"matching: {verified} photo pairs share verified matches", verified))
    seconds["matching"] = time.perf_counter() - start
    start = time.perf_counter()
    models = _map(pc, db, root, work / "sparse", len(photos), options, report)
    seconds["mapping"] = time.perf_counter() - start

    ranked = sorted(models.items(), key=lambda kv: -kv[1].num_reg_images())
    # COLMAP may register a photo in two models (they overlap by up to max_model_overlap photos):
    # a photo belongs to the largest model that holds it, and the parts list only the photos they add.
    part_of: dict[str, int] = {}
    parts: list[list[str]] = []
    for _, rec in ranked:
        names = sorted(rec.images[i].name for i in rec.reg_image_ids())
        own = [n for n in names if n not in part_of]
        if own:
            part_of.update((n, len(parts)) for n in own)
            parts.append(names if not parts else own)
    result = SfmResult(
        photo_dir=root,
        photos=[
            PhotoStatus(p.name, features.get(p.name, 0), matched.get(p.name, 0), part_of.get(p.name)) for p in photos
        ],
        parts=parts,
        camera_mode=mode,
        exif_focal=sorted(name for name, has in exif.items() if has),
        seconds=seconds,
    )
    if ranked:
        best_index, best = ranked[0]
        result.points = best.num_points3D()
        result.reprojection_error = float(best.compute_mean_reprojection_error())
        result.model_dir = work / "sparse" / str(best_index)
        best.write(result.model_dir)
    result.warnings = diagnose(result, options)
    report(
        SfmProgress(
            "mapping",
            len(photos),
            len(photos),
            f"mapping: {len(result.registered)} of {len(photos)} photos registered, {result.points} points",
        )
    )

    start = time.perf_counter()
    report(SfmProgress("undistortion", 0, 1, "undistorting the registered photos to pinhole images"))
    result.dense_dir = undistort(pc, result, work / "dense", options)
    seconds["undistortion"] = time.perf_counter() - start
    report(SfmProgress("undistortion", 1, 1, "undistortion done"))
    return result


def undistort(pc: Any, result: SfmResult, out: Path, options: SfmOptions) -> Path:
    """Write the largest model's photos undistorted to a pinhole camera (``out/images``, ``out/sparse``)."""
    assert result.model_dir is not None
    undistortion = pc.UndistortCameraOptions()
    undistortion.max_image_size = options.max_dim or -1
    pc.undistort_images(
        out,
        result.model_dir,
        result.photo_dir,
        output_type="COLMAP",
        undistort_options=undistortion,
        num_threads=options.num_threads,
    )
    return out


def load_model(model_dir: Path) -> pycolmap.Reconstruction:
    """A COLMAP model folder read with pycolmap (to rename images or compare cameras)."""
    pc = _pycolmap()
    return pc.Reconstruction(model_dir)
