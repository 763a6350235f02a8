"""Write a synthetic sample as an MVSNet scene folder with its ground truth.

Layout::

    images/{id:08d}.png | .jpg     # .jpg for the views the sensor compressed (the exact bytes)
    cams/{id:08d}_cam.txt          # mvs.io.cams.write_cam, depth line from the GT depth
    pair.txt                       # mvs.io.pair.write_pair, colmap2mvsnet scores
    gt_depths/{id:08d}.pfm         # metric z-depth, 0 where no surface
    gt_points.ply                  # mvs.io.ply.write_ply: float32 x y z + uint8 r g b, visible surface

The folder is assembled next to ``out_dir`` and renamed into place, so a reader never sees half a
scene (training caches may generate concurrently).
"""

from __future__ import annotations

import io
import os
import shutil
import uuid
from pathlib import Path

import numpy as np
from PIL import Image

from mvs.check import require
from mvs.errors import ConfigError
from mvs.io.cams import write_cam
from mvs.io.pair import write_pair
from mvs.io.pfm import write_pfm
from mvs.io.ply import write_ply
from mvs.synth.generate import DEFAULT_SIZE, SynthSample, backproject_pixels, generate_sample

LAYOUT_ENTRIES = ("images", "cams", "gt_depths", "pair.txt", "gt_points.ply")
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


def write_scene(sample: SynthSample, out_dir: str | os.PathLike, overwrite: bool = False) -> Path:
    """Write ``sample`` as a scene folder (see the module docstring); returns its path.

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
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = out.parent / f".{out.name}.partial-{uuid.uuid4().hex[:8]}"
    staging.mkdir()
    try:
        for sub in ("images", "cams", "gt_depths"):
            (staging / sub).mkdir()
        for vid in sample.view_ids:
            if vid in sample.jpeg:
                (staging / "images" / f"{vid:08d}.jpg").write_bytes(sample.jpeg[vid])
            else:
                (staging / "images" / f"{vid:08d}.png").write_bytes(_png_bytes(sample.images[vid]))
            write_cam(staging / "cams" / f"{vid:08d}_cam.txt", sample.cameras[vid])
            write_pfm(staging / "gt_depths" / f"{vid:08d}.pfm", sample.gt_depths[vid])
        write_pair(staging / "pair.txt", sample.pairs)
        write_ply(staging / "gt_points.ply", *surface_points(sample))
        if not out.exists():
            os.replace(staging, out)
        elif not any(out.iterdir()):
            out.rmdir()
            os.replace(staging, out)
        else:
            for name in LAYOUT_ENTRIES:
                target = out / name
                if target.is_dir():
                    shutil.rmtree(target)
                elif target.exists():
                    target.unlink()
                os.replace(staging / name, target)
    finally:
        if staging.exists():
            shutil.rmtree(staging)
    return out


def generate_scene(out_dir: str | os.PathLike, seed: int, kind: str = "object", views: int | None = None,
                   size: tuple[int, int] = DEFAULT_SIZE, overwrite: bool = False) -> Path:
    """Generate a synthetic scene and write it to ``out_dir`` (see :func:`write_scene`).

    Same arguments, same bytes: every file is a function of (seed, kind, views, size).

    Returns:
        ``out_dir`` as a Path.
    """
    return write_scene(generate_sample(seed, kind, views, size), out_dir, overwrite=overwrite)
