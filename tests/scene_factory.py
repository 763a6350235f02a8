"""Tiny valid MVSNet scenes for tests, with switches to break them.

:func:`write_scene` writes random-noise images, a ring of cameras looking at the origin and a
pair file choosing the nearest cameras on the ring. Keyword arguments leave files out, override
cameras or the pair file, add stray files or change image sizes and formats, so that each
refusal of the scene loader can be provoked in one call. Tests may also edit the files after.

Import it from a test module in ``tests/`` as ``from scene_factory import write_scene``.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from mvs.io.cams import Camera, write_cam
from mvs.io.images import write_png
from mvs.io.pair import PairList, write_pair
from mvs.io.pfm import write_pfm


@dataclass(frozen=True)
class FactoryScene:
    """What :func:`write_scene` wrote.

    Attributes:
        root: the scene folder.
        cameras: view id -> camera as written (views whose camera file was skipped included).
        pairs: the pair list as written.
        image_paths: view id -> image file (skipped images excluded).
        images: view id -> (H, W, 3) uint8 pixels as generated (before JPEG compression).
    """

    root: Path
    cameras: dict[int, Camera]
    pairs: PairList
    image_paths: dict[int, Path]
    images: dict[int, np.ndarray]

    def cam_path(self, view_id: int) -> Path:
        """``cams/{id:08d}_cam.txt``."""
        return self.root / "cams" / f"{view_id:08d}_cam.txt"

    @property
    def pair_path(self) -> Path:
        """``pair.txt``."""
        return self.root / "pair.txt"


def ring_camera(index: int, num_views: int, size: tuple[int, int], radius: float = 3.0, height: float = 0.6) -> Camera:
    """Camera ``index`` of ``num_views`` on a horizontal circle, looking at the world origin.

    World z is up; camera x right, y down, z forward. Focal length 0.8 W, principal point at the
    image centre ((W - 1) / 2, (H - 1) / 2 with integer coordinates at pixel centres), depth range
    [radius - 1.5, radius + 1.5].

    Args:
        size: ``(W, H)`` of the image the camera belongs to.
    """
    width, height_px = size
    angle = 2.0 * math.pi * index / num_views
    center = np.array([radius * math.cos(angle), radius * math.sin(angle), height])
    forward = -center / np.linalg.norm(center)
    x_axis = np.cross(np.array([0.0, 0.0, -1.0]), forward)
    x_axis /= np.linalg.norm(x_axis)
    y_axis = np.cross(forward, x_axis)
    R = np.stack([x_axis, y_axis, forward])  # rows: camera axes in world coordinates
    cam_T_world = np.eye(4)
    cam_T_world[:3, :3] = R
    cam_T_world[:3, 3] = -R @ center
    focal = 0.8 * width
    K = np.array([[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height_px - 1) / 2.0], [0.0, 0.0, 1.0]])
    return Camera(K=K, cam_T_world=cam_T_world, depth_min=radius - 1.5, depth_max=radius + 1.5)


def ring_pairs(view_ids: list[int], num_src: int) -> PairList:
    """For each view, the ``num_src`` nearest other views on the ring, nearest first."""
    n = len(view_ids)
    pairs: PairList = {}
    for i, ref in enumerate(view_ids):
        others = sorted((min(abs(i - j), n - abs(i - j)), j) for j in range(n) if j != i)
        pairs[ref] = [(view_ids[j], round(10.0 / (1.0 + steps), 4)) for steps, j in others[:num_src]]
    return pairs


def write_scene(
    root: Path,
    *,
    num_views: int = 4,
    size: tuple[int, int] = (32, 24),
    sizes: Mapping[int, tuple[int, int]] | None = None,
    image_format: str = "png",
    formats: Mapping[int, str] | None = None,
    seed: int = 0,
    num_src: int = 2,
    first_id: int = 0,
    pairs: PairList | None = None,
    pair_text: str | None = None,
    cameras: Mapping[int, Camera] | None = None,
    cam_texts: Mapping[int, str] | None = None,
    skip_images: Collection[int] = (),
    skip_cams: Collection[int] = (),
    skip: Collection[str] = (),
    extra_files: Mapping[str, bytes] | None = None,
    with_gt: bool = False,
) -> FactoryScene:
    """Write a small MVSNet scene into ``root`` (created if needed).

    Args:
        root: the scene folder.
        num_views: views with ids ``first_id, first_id + 1, ...``.
        size: ``(W, H)`` of every image, unless ``sizes`` gives another for a view.
        image_format: ``"png"`` (lossless) or ``"jpg"``; ``formats`` overrides it per view.
        seed: seed of the random images.
        num_src: source views per reference in the generated pair file.
        pairs: pair list to write instead of the generated one.
        pair_text: raw text of ``pair.txt`` instead of any pair list.
        cameras: cameras to write instead of the ring ones, per view id.
        cam_texts: raw text of camera files, per view id.
        skip_images, skip_cams: view ids whose image / camera file is not written.
        skip: top-level names (``"images"``, ``"cams"``, ``"pair.txt"``) not written at all.
        extra_files: more files, path relative to ``root`` -> bytes.
        with_gt: also write ``gt_depths/{id:08d}.pfm`` (constant depth 3) and ``gt_points.ply``.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    view_ids = list(range(first_id, first_id + num_views))
    sizes = dict(sizes or {})
    formats = dict(formats or {})

    written_cams: dict[int, Camera] = {}
    image_paths: dict[int, Path] = {}
    images: dict[int, np.ndarray] = {}
    for i, view_id in enumerate(view_ids):
        view_size = sizes.get(view_id, size)
        written_cams[view_id] = (cameras or {}).get(view_id) or ring_camera(i, num_views, view_size)
        width, height = view_size
        images[view_id] = rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)

    if "images" not in skip:
        (root / "images").mkdir(exist_ok=True)
        for view_id in view_ids:
            if view_id in skip_images:
                continue
            fmt = formats.get(view_id, image_format)
            path = root / "images" / f"{view_id:08d}.{fmt}"
            if fmt == "png":
                write_png(path, images[view_id])
            else:
                Image.fromarray(images[view_id]).save(path, format="JPEG", quality=90)
            image_paths[view_id] = path

    if "cams" not in skip:
        (root / "cams").mkdir(exist_ok=True)
        for view_id in view_ids:
            if view_id in skip_cams:
                continue
            path = root / "cams" / f"{view_id:08d}_cam.txt"
            if cam_texts is not None and view_id in cam_texts:
                path.write_text(cam_texts[view_id])
            else:
                write_cam(path, written_cams[view_id])

    written_pairs = pairs if pairs is not None else ring_pairs(view_ids, num_src)
    if "pair.txt" not in skip:
        if pair_text is not None:
            (root / "pair.txt").write_text(pair_text)
        else:
            write_pair(root / "pair.txt", written_pairs)

    if with_gt:
        (root / "gt_depths").mkdir(exist_ok=True)
        for view_id in view_ids:
            width, height = sizes.get(view_id, size)
            write_pfm(root / "gt_depths" / f"{view_id:08d}.pfm", np.full((height, width), 3.0, np.float32))
        (root / "gt_points.ply").write_text(
            "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
            "property float z\nend_header\n0 0 0\n"
        )

    for rel, data in (extra_files or {}).items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)

    return FactoryScene(root, written_cams, written_pairs, image_paths, images)
