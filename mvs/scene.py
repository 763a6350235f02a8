"""Scenes in the MVSNet layout: loading with up-front validation, and the resolution policy.

Layout of a scene folder::

    images/{id:08d}.jpg|.jpeg|.png     one image per view (extension case-insensitive)
    cams/{id:08d}_cam.txt              its camera (see :mod:`mvs.io.cams`)
    pair.txt                           source views per reference view (see :mod:`mvs.io.pair`)
    gt_depths/{id:08d}.pfm             optional ground-truth depth maps
    gt_points.ply                      optional ground-truth point cloud

:func:`load_scene` refuses an unusable scene before any computation starts, with a
:class:`~mvs.errors.SceneError` (or :class:`~mvs.errors.CameraError` when every problem is in a
camera file) whose message starts with the first problem found, naming the file, the line where
there is one, and what is wrong; further problems follow, one per line. Other files at the top
level of the scene are ignored; any file in ``images/`` or ``cams/`` that does not follow the
naming pattern is refused, because it usually means the folder is not what the user thinks.

Resolution policy (:func:`processed_size`, :func:`prepare_view`): downscale (never upscale) so
that the longer side is at most ``max_dim``, then RESIZE (not crop) each side down to the nearest
multiple of ``divisor``. The two axes may therefore be scaled by slightly different factors
``sx = W'/W`` and ``sy = H'/H``; the camera follows through :meth:`mvs.io.cams.Camera.scaled`.

Convention (as :mod:`mvs.geometry`): integer pixel coordinates are pixel centres, so the stored
image spans ``[-0.5, W - 0.5]``. Pillow's resize maps the centre of output pixel ``u'`` to
``(u' + 0.5) / sx - 0.5`` in the input, which is exactly what ``Camera.scaled`` does to K
(``f' = s f``, ``c' = (c + 0.5) s - 0.5``), so image and camera stay consistent.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NoReturn

import numpy as np
from PIL import Image

from mvs.errors import CameraError, ConfigError, SceneError
from mvs.io.cams import Camera, read_cam
from mvs.io.images import read_image
from mvs.io.pair import PairLines, PairList, read_pair_with_lines

__all__ = [
    "DEFAULT_DIVISOR",
    "Scene",
    "SceneView",
    "load_scene",
    "prepare_view",
    "processed_size",
    "read_image",
]

IMAGE_DIR = "images"
CAM_DIR = "cams"
PAIR_FILE = "pair.txt"
GT_DEPTH_DIR = "gt_depths"
GT_POINTS_FILE = "gt_points.ply"

IMAGE_NAME = re.compile(r"^(\d{8})\.(jpg|jpeg|png)$", re.IGNORECASE)
CAM_NAME = re.compile(r"^(\d{8})_cam\.txt$")

DEFAULT_DIVISOR = 8
"""The recurrent U-Net pools twice (needs multiples of 4); 8 leaves a margin for variants."""

_MAX_LISTED = 10
"""At most this many names are listed in one problem line (the count is always given)."""


@dataclass(frozen=True)
class SceneView:
    """One view of a scene.

    Attributes:
        id: the view id (the number in its file names).
        image_path: the image file.
        camera: its camera, K in pixels of the image as stored.
        sources: ``(source id, score)`` pairs, best first, restricted to views of the scene.
        image_size: ``(W, H)`` of the image as measured when the scene was loaded (None when a
            view is built by hand).
    """

    id: int
    image_path: Path
    camera: Camera
    sources: list[tuple[int, float]]
    image_size: tuple[int, int] | None = None

    @property
    def source_ids(self) -> list[int]:
        """The source view ids, best first."""
        return [src for src, _ in self.sources]


@dataclass(frozen=True)
class Scene:
    """A validated scene.

    Attributes:
        root: the scene folder.
        views: view id -> view, in increasing id order.
        gt_depth_dir: ``gt_depths/`` when present.
        gt_points_path: ``gt_points.ply`` when present.
    """

    root: Path
    views: dict[int, SceneView]
    gt_depth_dir: Path | None = None
    gt_points_path: Path | None = None

    def __post_init__(self) -> None:
        for view_id, view in self.views.items():
            if view.id != view_id:
                raise SceneError(f"{self.root}: view stored under id {view_id} has id {view.id}")
        object.__setattr__(self, "views", {v: self.views[v] for v in sorted(self.views)})

    @property
    def view_ids(self) -> list[int]:
        """The view ids, increasing."""
        return sorted(self.views)

    def __len__(self) -> int:
        return len(self.views)

    def view(self, view_id: int) -> SceneView:
        """The view with this id.

        Raises:
            SceneError: the id is not a view of the scene.
        """
        if view_id not in self.views:
            raise SceneError(f"{self.root}: view {view_id} is not in the scene (views {_id_list(self.view_ids)})")
        return self.views[view_id]

    def camera(self, view_id: int) -> Camera:
        """The camera of a view, K in pixels of the stored image."""
        return self.view(view_id).camera

    def gt_depth_path(self, view_id: int) -> Path | None:
        """``gt_depths/{id:08d}.pfm`` when that file exists, else None."""
        if self.gt_depth_dir is None:
            return None
        path = self.gt_depth_dir / f"{view_id:08d}.pfm"
        return path if path.is_file() else None


def _id_list(ids: Sequence[int]) -> str:
    if not ids:
        return "none"
    shown = ", ".join(str(i) for i in ids[:_MAX_LISTED])
    return shown + (f", ... ({len(ids)} in all)" if len(ids) > _MAX_LISTED else "")


def _name_list(paths: Sequence[Path]) -> str:
    shown = ", ".join(str(p) for p in paths[:_MAX_LISTED])
    return shown + (f", ... ({len(paths)} in all)" if len(paths) > _MAX_LISTED else "")


class _Problems:
    """Problems found so far; raised together so the user can fix several at once."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.items: list[tuple[str, bool]] = []  # (message, is a camera problem)

    def add(self, message: str, camera: bool = False) -> None:
        self.items.append((message, camera))

    def raise_if_any(self) -> None:
        if self.items:
            self.fail()

    def fail(self) -> NoReturn:
        first, *rest = [m for m, _ in self.items]
        message = first
        if rest:
            message += f"\n... and {len(rest)} more problem(s) in scene {self.root}:\n" + "\n".join(
                f"  {m}" for m in rest
            )
        error = CameraError if all(is_cam for _, is_cam in self.items) else SceneError
        raise error(message)


def _list_dir(folder: Path, pattern: re.Pattern[str], problems: _Problems, expected: str) -> dict[int, list[Path]]:
    """id -> files in ``folder`` whose names match ``pattern``; other entries become one problem."""
    by_id: dict[int, list[Path]] = {}
    unexpected: list[Path] = []
    for entry in sorted(folder.iterdir()):
        match = pattern.match(entry.name)
        if match is None or not entry.is_file():
            unexpected.append(entry)
            continue
        by_id.setdefault(int(match.group(1)), []).append(entry)
    if unexpected:
        problems.add(
            f"{folder}: {len(unexpected)} unexpected entr{'y' if len(unexpected) == 1 else 'ies'} "
            f"(expected only files named {expected}): {_name_list(unexpected)}"
        )
    return by_id


def _check_layout(root: Path) -> tuple[Path, Path, Path]:
    """The images folder, the cams folder and the pair file; raises if any is missing."""
    if not root.exists():
        raise SceneError(f"{root}: scene folder does not exist")
    if not root.is_dir():
        raise SceneError(f"{root}: scene path is not a folder")
    image_dir, cam_dir, pair_path = root / IMAGE_DIR, root / CAM_DIR, root / PAIR_FILE
    missing = [
        f"{path}: {what} is missing"
        for path, ok, what in (
            (image_dir, image_dir.is_dir(), "images folder (images/{id:08d}.jpg|png)"),
            (cam_dir, cam_dir.is_dir(), "cameras folder (cams/{id:08d}_cam.txt)"),
            (pair_path, pair_path.is_file(), "pair file (pair.txt)"),
        )
        if not ok
    ]
    if missing:
        extra = f"\n... and also: {'; '.join(missing[1:])}" if len(missing) > 1 else ""
        raise SceneError(f"{missing[0]}; not an MVSNet scene folder{extra}")
    return image_dir, cam_dir, pair_path


def _check_pairs(pair_path: Path, pairs: PairList, lines: PairLines, view_ids: set[int], problems: _Problems) -> None:
    """Every reference and source of the pair file is a view, and every view is a reference."""
    for ref, sources in pairs.items():
        ref_line, src_line = lines[ref]
        if ref not in view_ids:
            problems.add(f"{pair_path}:{ref_line}: reference view {ref} has no image in the scene")
        unknown = [src for src, _ in sources if src not in view_ids]
        if unknown:
            problems.add(
                f"{pair_path}:{src_line}: source view(s) {_id_list(unknown)} of view {ref} are not views "
                f"of the scene (views {_id_list(sorted(view_ids))})"
            )
    unpaired = sorted(view_ids - set(pairs))
    if unpaired:
        problems.add(f"{pair_path}: view(s) {_id_list(unpaired)} have images but no entry in the pair file")


def _select(
    root: Path,
    pair_path: Path,
    view_ids: list[int],
    pairs: PairList,
    lines: PairLines,
    views: Sequence[int] | None,
    max_views: int | None,
    problems: _Problems,
) -> dict[int, list[tuple[int, float]]]:
    """The selected reference ids with their sources restricted to the selection (raises on failure)."""
    selected = view_ids
    if views is not None:
        wanted = sorted(set(views))
        known = set(view_ids)
        unknown = [v for v in wanted if v not in known]
        if unknown:
            problems.add(
                f"{root}: requested view(s) {_id_list(unknown)} are not in the scene (views {_id_list(view_ids)})"
            )
            problems.fail()
        selected = wanted
    if max_views is not None:
        selected = selected[:max_views]
    if len(selected) < 2:
        what = "the scene has" if views is None and max_views is None else "the selection keeps"
        problems.add(
            f"{root}: {what} {len(selected)} view(s) ({_id_list(selected)}); at least 2 are needed "
            "(a reference and a source view)"
        )
        problems.fail()
    chosen = set(selected)
    result: dict[int, list[tuple[int, float]]] = {}
    for ref in selected:
        sources = [(src, score) for src, score in pairs[ref] if src in chosen]
        if not sources:
            listed = [src for src, _ in pairs[ref]]
            reason = (
                "lists no source views"
                if not listed
                else f"has none of its source views ({_id_list(listed)}) among the selected views"
            )
            problems.add(f"{pair_path}:{lines[ref][1]}: view {ref} {reason}; each reference needs at least one")
        result[ref] = sources
    problems.raise_if_any()
    return result


def _check_principal_point(cam: Camera, size: tuple[int, int], cam_path: Path, image_path: Path) -> str | None:
    """A message when the principal point lies outside the image (cameras for another resolution)."""
    width, height = size
    cx, cy = float(cam.K[0, 2]), float(cam.K[1, 2])
    if -0.5 <= cx <= width - 0.5 and -0.5 <= cy <= height - 0.5:  # pixel centres: image spans [-0.5, W - 0.5]
        return None
    return (
        f"{cam_path}: principal point ({cx:.6g}, {cy:.6g}) lies outside the {width}x{height} image "
        f"{image_path.name}; the camera was probably calibrated for another image resolution"
    )


def load_scene(root: str | os.PathLike, views: Sequence[int] | None = None, max_views: int | None = None) -> Scene:
    """Load and validate a scene in the MVSNet layout.

    Checks, in this order, stopping after a stage that found problems:

    1. the folder, ``images/``, ``cams/`` and ``pair.txt`` exist;
    2. file names: unexpected entries in ``images/`` or ``cams/``, two images for one id, an image
       without a camera or a camera without an image; the pair file's structure, its ids against
       the views, every view listed in it;
    3. the selection (``views``, then the first ``max_views`` of it): known ids, at least two views,
       every selected reference with at least one selected source view;
    4. for the selected views only: every camera file (finite, invertible K; orthonormal rotation;
       0 < depth_min < depth_max) and every image, fully decoded once (truncation), with the
       principal point inside the image.

    Images may have different sizes across views.

    Args:
        root: the scene folder.
        views: ids of the views to keep (None: all); sources are restricted to the kept views.
        max_views: keep only the first this many of the (selected) views, by increasing id.

    Returns:
        The scene; its views are sorted by id, each source list restricted to the kept views.

    Raises:
        SceneError: a layout, naming, pair or image problem, or a bad selection.
        CameraError: when every problem found is in a camera file.
        ConfigError: ``max_views`` < 1, or ``views`` holding something other than integers.
    """
    if max_views is not None and (isinstance(max_views, bool) or not isinstance(max_views, int) or max_views < 1):
        raise ConfigError(f"max_views must be an integer >= 1, got {max_views!r}")
    if views is not None:
        bad = [v for v in views if isinstance(v, bool) or not isinstance(v, int | np.integer)]
        if bad:
            raise ConfigError(f"views must be integer view ids, got {bad!r}")
        views = [int(v) for v in views]
    root = Path(root)
    image_dir, cam_dir, pair_path = _check_layout(root)
    problems = _Problems(root)

    images = _list_dir(image_dir, IMAGE_NAME, problems, "{id:08d}.jpg|png")
    cams = _list_dir(cam_dir, CAM_NAME, problems, "{id:08d}_cam.txt")
    for view_id, paths in sorted(images.items()):
        if len(paths) > 1:
            problems.add(f"{image_dir}: view {view_id} has {len(paths)} images: {_name_list(paths)}; keep one")
    for view_id in sorted(set(images) - set(cams)):
        problems.add(f"{images[view_id][0]}: image has no camera file {cam_dir / f'{view_id:08d}_cam.txt'}")
    for view_id in sorted(set(cams) - set(images)):
        problems.add(f"{cams[view_id][0]}: camera has no image {image_dir / f'{view_id:08d}.jpg|png'}")
    try:
        pairs, lines = read_pair_with_lines(pair_path)
    except SceneError as exc:
        problems.add(str(exc))
        problems.fail()
    _check_pairs(pair_path, pairs, lines, set(images), problems)

    gt_depth_dir, gt_points_path = root / GT_DEPTH_DIR, root / GT_POINTS_FILE
    if gt_depth_dir.exists() and not gt_depth_dir.is_dir():
        problems.add(f"{gt_depth_dir}: expected a folder of ground-truth depth maps, found a file")
    if gt_points_path.exists() and not gt_points_path.is_file():
        problems.add(f"{gt_points_path}: expected a ground-truth point cloud file, found a folder")
    problems.raise_if_any()

    view_ids = sorted(set(images) & set(cams))
    selection = _select(root, pair_path, view_ids, pairs, lines, views, max_views, problems)

    scene_views: dict[int, SceneView] = {}
    for view_id, sources in selection.items():
        image_path = images[view_id][0]
        cam_path = cams[view_id][0]
        try:
            camera = read_cam(cam_path)
        except CameraError as exc:
            problems.add(str(exc), camera=True)
            camera = None
        try:
            pixels = read_image(image_path)
        except SceneError as exc:
            problems.add(str(exc))
            continue
        size = (int(pixels.shape[1]), int(pixels.shape[0]))
        if camera is None:
            continue
        outside = _check_principal_point(camera, size, cam_path, image_path)
        if outside is not None:
            problems.add(outside, camera=True)
            continue
        scene_views[view_id] = SceneView(view_id, image_path, camera, sources, size)
    problems.raise_if_any()

    return Scene(
        root=root,
        views=scene_views,
        gt_depth_dir=gt_depth_dir if gt_depth_dir.is_dir() else None,
        gt_points_path=gt_points_path if gt_points_path.is_file() else None,
    )


def processed_size(width: int, height: int, max_dim: int | None, divisor: int = DEFAULT_DIVISOR) -> tuple[int, int]:
    """The ``(W', H')`` an image of ``width x height`` is resized to before the network.

    Downscale keeping the aspect ratio so that ``max(W', H') <= max_dim`` (never upscale), then
    floor each side to a multiple of ``divisor``. Integer arithmetic, so no rounding surprises.

    >>> processed_size(1600, 1200, 640)
    (640, 480)
    >>> processed_size(1920, 1080, 640)
    (640, 360)
    >>> processed_size(30, 20, 640)
    (24, 16)

    Args:
        width, height: size of the stored image in pixels, >= 1.
        max_dim: longest side allowed after resizing; None for no limit.
        divisor: both output sides are multiples of it, >= 1.

    Raises:
        ConfigError: ``divisor`` < 1, ``max_dim`` < ``divisor``, or a non-positive size.
        SceneError: the image is so thin that a side would become 0.
    """
    if width < 1 or height < 1:
        raise ConfigError(f"image size must be positive, got {width}x{height}")
    if divisor < 1:
        raise ConfigError(f"divisor must be >= 1, got {divisor}")
    if max_dim is not None and max_dim < divisor:
        raise ConfigError(f"max_dim must be >= divisor {divisor}, got {max_dim}")
    longest = max(width, height)
    if max_dim is not None and longest > max_dim:
        scaled_w, scaled_h = width * max_dim // longest, height * max_dim // longest
    else:
        scaled_w, scaled_h = width, height
    out_w, out_h = scaled_w // divisor * divisor, scaled_h // divisor * divisor
    if out_w == 0 or out_h == 0:
        raise SceneError(
            f"a {width}x{height} image becomes {scaled_w}x{scaled_h} for max_dim {max_dim}, "
            f"smaller than the divisor {divisor} on one side; the image is too thin"
        )
    return out_w, out_h


def prepare_view(
    scene: Scene, view_id: int, max_dim: int | None, divisor: int = DEFAULT_DIVISOR
) -> tuple[np.ndarray, Camera]:
    """The image of a view at the processing resolution and its camera to match.

    The image is resized (never cropped) with Pillow's Lanczos filter, which is antialiased when
    downscaling; the camera is ``Camera.scaled(sx, sy)`` with ``sx = W'/W`` and ``sy = H'/H``
    (pixel centres: a point at ``(u, v)`` in the stored image is at
    ``((u + 0.5) sx - 0.5, (v + 0.5) sy - 0.5)`` in the returned one).

    Args:
        scene: a loaded scene.
        view_id: a view of it.
        max_dim, divisor: as in :func:`processed_size`.

    Returns:
        ``(image, camera)``: (H', W', 3) uint8, and the scaled camera (same extrinsic and range).

    Raises:
        SceneError: unknown view, unreadable image, image too small.
        ConfigError: bad ``max_dim`` or ``divisor``.
    """
    view = scene.view(view_id)
    image = read_image(view.image_path)
    height, width = image.shape[:2]
    if view.image_size is not None and view.image_size != (width, height):
        raise SceneError(
            f"{view.image_path}: image is now {width}x{height} but was "
            f"{view.image_size[0]}x{view.image_size[1]} when the scene was loaded; reload the scene"
        )
    try:
        out_w, out_h = processed_size(width, height, max_dim, divisor)
    except SceneError as exc:
        raise SceneError(f"{view.image_path}: {exc}") from None
    if (out_w, out_h) == (width, height):
        return image, view.camera
    resized = Image.fromarray(image).resize((out_w, out_h), resample=Image.Resampling.LANCZOS)
    camera = view.camera.scaled(out_w / width, out_h / height)
    return np.asarray(resized, dtype=np.uint8), camera
