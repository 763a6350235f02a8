"""Write a synthetic sample as an MVSNet scene folder with its ground truth.

Layout::

    images/{id:08d}.png | .jpg     # .jpg for the views the sensor compressed (the exact bytes)
    cams/{id:08d}_cam.txt          # mvs.io.cams.write_cam, depth line from the GT depth
    pair.txt                       # mvs.io.pair.write_pair, colmap2mvsnet scores
    gt_depths/{id:08d}.pfm         # metric z-depth, 0 where no surface
    gt_points.ply                  # mvs.io.ply.write_ply: float32 x y z + uint8 r g b, visible surface

The folder is assembled next to ``out_dir`` and renamed into place (:func:`mvs.scene_writer.staged_scene`),
so a reader never sees half a scene (training caches may generate concurrently).
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
from PIL import Image

from mvs.check import require
from mvs.errors import ConfigError
from mvs.scene_writer import staged_scene
from mvs.synth.generate import DEFAULT_SIZE, SynthSample, backproject_pixels, generate_sample

POINT_VOXEL_FOOTPRINTS = 1.0  # gt_points keeps one point per voxel of the median pixel footprint


def surface_points(sample: SynthSample) -> tuple[np.ndarray, np.ndarray]:
    """The visible surface: every valid GT pixel of every view back-projected, coloured by its image,
    thinned to one point per voxel the size of the median pixel footprint (first view wins).

    Returns:
        points (N, 3) float32 world coordinates and colours (N, 3) uint8.
    """
    points, colors, footprints = [], [], []
    for i, cam in enumerate(sample.cameras):
        rows, cols = np.nonzero(sample.gt_depths[i] > 0)
        points.append(backproject_pixels(cam, sample.gt_depths[i], rows, cols))
        colors.append(sample.images[i, rows, cols])
        footprints.append(sample.gt_depths[i, rows, cols] / cam.K[0, 0])
    pts = np.concatenate(points)
    cols = np.concatenate(colors)
    voxel = POINT_VOXEL_FOOTPRINTS * float(np.median(np.concatenate(footprints)))
    keys = np.floor((pts - pts.min(axis=0)) / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    first.sort()
    return pts[first].astype(np.float32), cols[first]


def _png_bytes(image: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG")
    return buffer.getvalue()


def write_sample(sample: SynthSample, out_dir: str | os.PathLike, overwrite: bool = False) -> Path:
    """Write ``sample`` as a scene folder (see the module docstring, :func:`mvs.scene_writer.staged_scene`);
    returns its path.

    Args:
        out_dir: the scene folder; must not exist or be empty unless ``overwrite``.
        overwrite: replace the layout entries of an existing scene (other files are kept).

    Raises:
        ConfigError: ``out_dir`` is a file, or holds files and ``overwrite`` is False.
    """
    out = Path(out_dir)
    require(not out.exists() or out.is_dir(), ConfigError, f"{out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise ConfigError(f"{out}: directory is not empty; choose a new folder or pass overwrite")
    with staged_scene(out, replace="entries") as scene:
        for vid in sample.view_ids:
            if vid in sample.jpeg:
                scene.write_image(vid, sample.jpeg[vid], "jpg")
            else:
                scene.write_image(vid, _png_bytes(sample.images[vid]), "png")
            scene.write_camera(vid, sample.cameras[vid])
            scene.write_gt_depth(vid, sample.gt_depths[vid])
        scene.write_pairs(sample.pairs)
        scene.write_gt_points(*surface_points(sample))
    return out


def generate_scene(out_dir: str | os.PathLike, seed: int, kind: str = "object", views: int | None = None,
                   size: tuple[int, int] = DEFAULT_SIZE, overwrite: bool = False) -> Path:
    """Generate a synthetic scene and write it to ``out_dir`` (see :func:`write_sample`).

    Same arguments, same bytes: every file is a function of (seed, kind, views, size).

    Returns:
        ``out_dir`` as a Path.
    """
    return write_sample(generate_sample(seed, kind, views, size), out_dir, overwrite=overwrite)
