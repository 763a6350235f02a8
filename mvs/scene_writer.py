"""Writing a scene folder, the layout :func:`mvs.scene.load_scene` reads, whole or not at all.

The one writer of scene folders: the importers (:func:`mvs.importers.scene_writer.write_imported_scene`) and
the synthetic scenes (:func:`mvs.synth.scene_writer.write_sample`) both write through :func:`staged_scene`.
Files go into a staging folder next to the destination, which is moved into place only when everything is
written (and, for an import, checked), so a reader never sees half a scene.
"""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Literal

import numpy as np

from mvs.io.cams import DEFAULT_NUM_DEPTH, Camera, write_cam
from mvs.io.pair import PairList, write_pair
from mvs.io.pfm import write_pfm
from mvs.io.ply import write_ply
from mvs.scene import CAM_DIR, GT_DEPTH_DIR, GT_POINTS_FILE, IMAGE_DIR, PAIR_FILE

Replace = Literal["folder", "entries"]
"""How a staged scene replaces a destination that holds files: ``folder``, the whole folder; ``entries``,
only the entries the staged scene has (the destination's other files are kept)."""


class SceneFolder:
    """A scene folder being written (the names of :mod:`mvs.scene`); ``root`` is the staging folder.

    ``images/`` and ``cams/`` exist from the start; ``gt_depths/`` once a ground-truth depth is written.
    """

    def __init__(self, root: Path) -> None:
        self.root = root
        (root / IMAGE_DIR).mkdir(parents=True, exist_ok=True)
        (root / CAM_DIR).mkdir(exist_ok=True)

    def image_stem(self, view_id: int) -> Path:
        """``images/{id:08d}``: the image of a view without its extension (jpg or png)."""
        return self.root / IMAGE_DIR / f"{view_id:08d}"

    def write_image(self, view_id: int, data: bytes, ext: str) -> Path:
        """An encoded image file (``ext``: jpg or png) as ``images/{id:08d}.{ext}``."""
        path = self.image_stem(view_id).with_suffix("." + ext)
        path.write_bytes(data)
        return path

    def write_camera(self, view_id: int, camera: Camera, num_depth: int = DEFAULT_NUM_DEPTH) -> None:
        """``cams/{id:08d}_cam.txt`` (:func:`mvs.io.cams.write_cam`)."""
        write_cam(self.root / CAM_DIR / f"{view_id:08d}_cam.txt", camera, num_depth)

    def write_gt_depth(self, view_id: int, depth: np.ndarray) -> None:
        """``gt_depths/{id:08d}.pfm``: (H, W) metric z-depth, 0 where no surface."""
        (self.root / GT_DEPTH_DIR).mkdir(exist_ok=True)
        write_pfm(self.root / GT_DEPTH_DIR / f"{view_id:08d}.pfm", depth)

    def write_pairs(self, pairs: PairList) -> None:
        """``pair.txt`` (:func:`mvs.io.pair.write_pair`)."""
        write_pair(self.root / PAIR_FILE, pairs)

    def write_gt_points(self, points: np.ndarray, colours: np.ndarray) -> None:
        """``gt_points.ply``: (N, 3) float32 points and (N, 3) uint8 colours."""
        write_ply(self.root / GT_POINTS_FILE, points, colours)


@contextmanager
def staged_scene(out_dir: str | os.PathLike, replace: Replace = "folder") -> Iterator[SceneFolder]:
    """Write a scene in a staging folder beside ``out_dir``; move it into place when the block ends normally.

    A destination that does not exist or is empty is replaced by the staged folder; one that holds files is
    replaced as ``replace`` says. The caller checks beforehand whether it may be replaced. On an exception
    the staging folder is deleted and the destination is left as it was.
    """
    out = Path(out_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = out.parent / f".{out.name}.staging-{uuid.uuid4().hex[:8]}"
    staging.mkdir()
    try:
        yield SceneFolder(staging)
        if out.is_dir() and not any(out.iterdir()):
            out.rmdir()
        if not out.exists():
            os.replace(staging, out)
        elif replace == "folder":
            trash = out.parent / f".{out.name}.replaced-{uuid.uuid4().hex[:8]}"
            os.replace(out, trash)
            os.replace(staging, out)
            shutil.rmtree(trash)
        else:
            for entry in sorted(staging.iterdir()):
                target = out / entry.name
                if target.is_dir():
                    shutil.rmtree(target)
                elif target.exists():
                    target.unlink()
                os.replace(entry, target)
    finally:
        if staging.exists():
            shutil.rmtree(staging)
