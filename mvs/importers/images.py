"""Photos without cameras: structure from motion (:mod:`mvs.sfm`), then the COLMAP importer.

``import_images`` runs SfM in a work folder beside the destination, imports the undistorted model
with :func:`mvs.importers.colmap.import_colmap` (depth ranges from the percentiles of the sparse
points each view observes, with a margin; ``pair.txt`` from the baseline-angle score of shared
points), and then adds to the scene::

    sparse/      the undistorted model (PINHOLE cameras) with its images renamed to the scene's
                 ``{id:08d}.jpg|png``, so ``nr2 import colmap SCENE`` reads it again
    sfm.json     what SfM made of every photo (features, matched photos, model part), timings, warnings

The warnings of the run (unregistered photos, dropped parts) go into the import result too.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from mvs.importers.colmap import import_colmap
from mvs.importers.scene_writer import IMPORT_FILE, ImportOptions, ImportResult
from mvs.sfm.options import SfmOptions
from mvs.sfm.reconstruct import Progress, SfmResult, load_model, run_sfm

SPARSE_DIR = "sparse"
SFM_FILE = "sfm.json"


def import_images(
    photo_dir: str | Path,
    out_dir: str | Path,
    options: ImportOptions | None = None,
    sfm: SfmOptions | None = None,
    *,
    progress: Progress | None = None,
    work_dir: str | Path | None = None,
) -> tuple[ImportResult, SfmResult]:
    """Recover cameras for a folder of photos and write an MVSNet scene with them.

    Args:
        photo_dir: JPEG/PNG photos (directly, or in its ``images/``).
        out_dir: the scene to write (new, empty, or an earlier import with ``options.overwrite``).
        options: pair and range options; its ``max_dim`` is ignored (``sfm.max_dim`` sizes the
            undistorted images).
        sfm: structure-from-motion settings.
        progress: SfM progress reports (see :class:`mvs.sfm.reconstruct.SfmProgress`).
        work_dir: where COLMAP's database and models go (default: beside ``out_dir``, removed after).

    Raises:
        SfmError: pycolmap missing, too few photos, too few registered.
        SceneError, CameraError, ConfigError: as :func:`mvs.importers.colmap.import_colmap`.
    """
    out_dir = Path(out_dir)
    options = options or ImportOptions()
    sfm = sfm or SfmOptions()
    keep_work = work_dir is not None
    work = Path(work_dir) if work_dir is not None else out_dir.parent / f".{out_dir.name}.sfm-{os.getpid()}"
    if not keep_work and work.exists():
        shutil.rmtree(work)
    try:
        result = run_sfm(photo_dir, work, sfm, progress)
        assert result.dense_dir is not None
        scene_options = ImportOptions(
            max_dim=None,
            num_src=options.num_src,
            margin=options.margin,
            num_depth=options.num_depth,
            rig_ratio=options.rig_ratio,
            overwrite=options.overwrite,
        )
        summary = import_colmap(
            result.dense_dir, out_dir, scene_options, source_format="images", source=str(result.photo_dir)
        )
        summary.warnings[:0] = result.warnings
        (out_dir / IMPORT_FILE).write_text(json.dumps(summary.to_dict(), indent=2) + "\n")
        (out_dir / SFM_FILE).write_text(json.dumps(result.to_dict(), indent=2) + "\n")
        write_scene_model(result.dense_dir / SPARSE_DIR, summary, out_dir / SPARSE_DIR)
    finally:
        if not keep_work:
            shutil.rmtree(work, ignore_errors=True)
    return summary, result


def write_scene_model(model_dir: Path, summary: ImportResult, out: Path) -> None:
    """Write the model of ``model_dir`` to ``out`` with every image named as the scene's file of its view."""
    reconstruction = load_model(model_dir)
    scene_name = {view.name: Path(view.image).name for view in summary.views}
    for image in reconstruction.images.values():
        image.name = scene_name[image.name]
    out.mkdir(parents=True, exist_ok=True)
    reconstruction.write(out)
