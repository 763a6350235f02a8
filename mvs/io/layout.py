"""The output layout of a depth folder: ``depths/``, ``confidence/`` and ``cams/`` per view.

Written by the engine (:mod:`mvs.pipeline`) and the NCC baseline, read by fusion, the metrics, the worker
(which stores each view's files as soon as they exist) and the service (which names the results). A job's
output folder also holds ``previews/`` (:func:`preview_files`), :data:`POINTS_FILE` and :data:`METRICS_FILE`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

if TYPE_CHECKING:
    from mvs.io.cams import Camera
    from mvs.scene import Scene


DEPTH_DIR = "depths"
"""``depths/{id:08d}.pfm``: metric depth of each view at the processed resolution."""
CONFIDENCE_DIR = "confidence"
"""``confidence/{id:08d}.pfm``: its confidence in [0, 1]."""
CAM_DIR = "cams"
"""``cams/{id:08d}_cam.txt``: the camera used (K at the processed resolution)."""
VIEW_DIRS = (DEPTH_DIR, CONFIDENCE_DIR, CAM_DIR)
"""The folders of the three files that make a view complete."""
PREVIEW_DIR = "previews"
"""``previews/{id:08d}_depth.png`` and ``previews/{id:08d}_confidence.png``."""
POINTS_FILE = "points.ply"
"""The fused point cloud."""
METRICS_FILE = "metrics.json"
"""What the reconstruction measured (``api_schemas.metrics.ReconstructionMetrics``)."""


class ViewFiles(NamedTuple):
    """The files of one view: metric depth, confidence (PFM) and the camera used (MVSNet text)."""

    depth: Path
    confidence: Path
    cam: Path


class ViewNames(NamedTuple):
    """The names of the files of one view inside an output folder (POSIX, as the service stores them)."""

    depth: str
    confidence: str
    cam: str


def view_names(view_id: int) -> ViewNames:
    """``depths/{id:08d}.pfm``, ``confidence/{id:08d}.pfm`` and ``cams/{id:08d}_cam.txt``."""
    stem = f"{view_id:08d}"
    return ViewNames(f"{DEPTH_DIR}/{stem}.pfm", f"{CONFIDENCE_DIR}/{stem}.pfm", f"{CAM_DIR}/{stem}_cam.txt")


def view_files(depth_dir: str | os.PathLike, view_id: int) -> ViewFiles:
    """The files of :func:`view_names` under ``depth_dir``."""
    root = Path(depth_dir)
    return ViewFiles(*(root / name for name in view_names(view_id)))


def preview_names(view_id: int) -> tuple[str, str]:
    """``previews/{id:08d}_depth.png`` and ``previews/{id:08d}_confidence.png``."""
    stem = f"{PREVIEW_DIR}/{view_id:08d}"
    return f"{stem}_depth.png", f"{stem}_confidence.png"


def preview_files(out_dir: str | os.PathLike, view_id: int) -> tuple[Path, Path]:
    """The files of :func:`preview_names` under ``out_dir``."""
    depth, confidence = preview_names(view_id)
    return Path(out_dir) / depth, Path(out_dir) / confidence


def view_done(depth_dir: str | os.PathLike, view_id: int) -> bool:
    """True when all three files of the view exist (each is written atomically, so the view is complete)."""
    return all(p.is_file() for p in view_files(depth_dir, view_id))


def depth_camera(scene: Scene, depth_dir: str | os.PathLike, view_id: int, size: tuple[int, int]) -> Camera:
    """The camera of a view at its depth map's resolution.

    Args:
        scene: the scene.
        depth_dir: the depth folder.
        view_id: the view.
        size: (H, W) of its depth map.

    Returns:
        ``depth_dir/cams/{id:08d}_cam.txt`` when it exists, else the scene camera scaled to ``size``.
    """
    from mvs.io.cams import read_cam  # here: the names of the layout import nothing but the standard library
    from mvs.io.images import image_size

    cam_path = view_files(depth_dir, view_id).cam
    if cam_path.is_file():
        return read_cam(cam_path)
    view = scene.view(view_id)
    width, height = view.image_size or image_size(view.image_path)
    return view.camera.scaled(size[1] / width, size[0] / height)
