"""A picture that shows whether imported cameras are right: a montage of the written views with
scene geometry projected through the written cameras.

Overlays, chosen by what the import knew:

- ``points``: the sparse points each view observes, coloured by depth from near (red) to far (blue)
  across the view's depth range: they must sit on image features.
- ``box``: the edges of the bounding box: they must enclose the object in every view.
- ``epipolar``: corners picked in the first view (crosses) and, in the others, the segments of their
  epipolar lines between the depth range's ends, in the same colours: each segment must cross the
  same scene feature.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from mvs.check import check_shape
from mvs.errors import ConfigError
from mvs.importers.depth_range import box_corners
from mvs.importers.scene_writer import ImportResult
from mvs.io.cams import Camera
from mvs.io.images import read_image
from mvs.scene import Scene, load_scene

TILE_WIDTH = 400
COLUMNS = 3
PALETTE = [
    (230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48), (145, 30, 180),
    (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212), (0, 128, 128), (220, 190, 255),
]  # fmt: skip
_BOX_EDGES = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]


def _project(camera: Camera, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) pixels and (N,) depths of (N, 3) world points."""
    check_shape(points, "N 3", "points")
    P = camera.projection()
    xyz = points @ P[:3, :3].T + P[:3, 3]
    z = xyz[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = xyz[:, :2] / z[:, None]
    return uv, z


def corner_points(image: np.ndarray, count: int = 12, border: int = 8) -> np.ndarray:
    """(count, 2) pixel positions of strong, spread-out corners (Shi-Tomasi score, one per grid cell).

    Args:
        image: (H, W, 3) uint8.
    """
    check_shape(image, "H W 3", "image")
    grey = image.astype(np.float64).mean(2)
    gy, gx = np.gradient(grey)
    kernel = np.ones(5) / 5.0

    def blur(a: np.ndarray) -> np.ndarray:
        a = np.apply_along_axis(lambda r: np.convolve(r, kernel, mode="same"), 1, a)
        return np.apply_along_axis(lambda c: np.convolve(c, kernel, mode="same"), 0, a)

    sxx, syy, sxy = blur(gx * gx), blur(gy * gy), blur(gx * gy)
    score = 0.5 * (sxx + syy) - np.sqrt(0.25 * (sxx - syy) ** 2 + sxy**2)  # smaller eigenvalue
    h, w = score.shape
    score[:border], score[-border:], score[:, :border], score[:, -border:] = 0, 0, 0, 0
    cols = max(1, int(round(np.sqrt(count * w / h))))
    rows = max(1, int(np.ceil(count / cols)))
    picks = []
    for r in range(rows):
        for c in range(cols):
            cell = score[r * h // rows : (r + 1) * h // rows, c * w // cols : (c + 1) * w // cols]
            y, x = np.unravel_index(np.argmax(cell), cell.shape)
            picks.append((cell[y, x], x + c * w // cols, y + r * h // rows))
    picks.sort(reverse=True)
    return np.array([(x, y) for _, x, y in picks[:count]], dtype=np.float64)


def _depth_colour(z: float, camera: Camera) -> tuple[int, int, int]:
    t = float(np.clip((z - camera.depth_min) / (camera.depth_max - camera.depth_min), 0.0, 1.0))
    return int(255 * (1 - t)), int(80 + 100 * (1 - abs(2 * t - 1))), int(255 * t)


def draw_overlay(
    scene: Scene,
    view_id: int,
    overlay: str,
    *,
    width: int = TILE_WIDTH,
    points: np.ndarray | None = None,
    seen: np.ndarray | None = None,
    box: tuple[np.ndarray, np.ndarray] | None = None,
    ref_id: int | None = None,
    ref_corners: np.ndarray | None = None,
) -> Image.Image:
    """One view, resized to ``width`` pixels across, with its overlay drawn at that size.

    Args:
        points: (N, 3) world points, for ``points``.
        seen: (N,) bool, the points this view observes.
        box: ``(box_min, box_max)``, each (3,), for ``box``.
        ref_id, ref_corners: the reference view and its (K, 2) corner pixels, for ``epipolar``.
    """
    view = scene.view(view_id)
    camera = view.camera
    full = Image.fromarray(read_image(view.image_path))
    s = width / full.width
    canvas = full.resize((width, max(1, round(full.height * s))), Image.Resampling.LANCZOS)
    draw = ImageDraw.Draw(canvas)

    def at(uv: np.ndarray) -> list[tuple[float, float]]:
        """Pixel centres of the full image -> the canvas."""
        return [(float((u + 0.5) * s - 0.5), float((v + 0.5) * s - 0.5)) for u, v in np.atleast_2d(uv)]

    if overlay == "points" and points is not None:
        chosen = points if seen is None else points[seen]
        uv, z = _project(camera, chosen)
        for (u, v), depth in zip(at(uv), z, strict=True):
            if depth > 0:
                draw.ellipse([u - 1.5, v - 1.5, u + 1.5, v + 1.5], fill=_depth_colour(depth, camera))
    elif overlay == "box" and box is not None:
        uv, z = _project(camera, box_corners(*box))
        corners = at(uv)
        for a, b in _BOX_EDGES:
            if z[a] > 0 and z[b] > 0:
                draw.line([corners[a], corners[b]], fill=(255, 220, 0), width=1)
    elif overlay == "epipolar" and ref_id is not None and ref_corners is not None:
        ref = scene.view(ref_id).camera
        for k, corner in enumerate(ref_corners):
            colour = PALETTE[k % len(PALETTE)]
            if view_id == ref_id:
                ((u, v),) = at(corner)
                draw.line([(u - 6, v), (u + 6, v)], fill=colour, width=2)
                draw.line([(u, v - 6), (u, v + 6)], fill=colour, width=2)
                continue
            depths = np.linspace(ref.depth_min, ref.depth_max, 64)
            rays = np.linalg.inv(ref.K) @ np.array([corner[0], corner[1], 1.0])
            world = (rays[None, :] * depths[:, None]) @ ref.world_T_cam[:3, :3].T + ref.world_T_cam[:3, 3]
            uv, z = _project(camera, world)
            segment = [p for p, depth in zip(at(uv), z, strict=True) if depth > 0]
            if len(segment) > 1:
                draw.line(segment, fill=colour, width=2)
    return canvas


def write_montage(
    result: ImportResult,
    path: str | os.PathLike,
    *,
    max_views: int = 6,
    overlay: str | None = None,
) -> str:
    """Write a montage of the first ``max_views`` written views with an overlay; return the overlay's name.

    The file is a JPEG when ``path`` ends in ``.jpg`` or ``.jpeg``, else a PNG.

    The overlay defaults to ``points`` when the import had sparse points, else ``box`` when it had a
    bounding box, else ``epipolar``.

    Raises:
        ConfigError: an unknown overlay, or one the import has no data for.
    """
    geometry = result.geometry
    has_points = geometry is not None and geometry.points is not None and geometry.visible is not None
    has_box = geometry is not None and geometry.box_min is not None and geometry.box_max is not None
    if overlay is None:
        overlay = "points" if has_points else "box" if has_box else "epipolar"
    if overlay not in ("points", "box", "epipolar"):
        raise ConfigError(f"overlay must be points, box or epipolar, got {overlay!r}")
    if (overlay == "points" and not has_points) or (overlay == "box" and not has_box):
        raise ConfigError(f"the import has no {overlay} to draw; use another overlay")
    scene = load_scene(result.out_dir)
    ids = scene.view_ids[:max_views]
    ref_id = ids[0]
    ref_corners = corner_points(read_image(scene.view(ref_id).image_path), count=8) if overlay == "epipolar" else None
    tiles = []
    for view_id in ids:
        tile = draw_overlay(
            scene,
            view_id,
            overlay,
            points=geometry.points if has_points else None,
            seen=geometry.visible[view_id] if has_points else None,
            box=(geometry.box_min, geometry.box_max) if has_box else None,
            ref_id=ref_id,
            ref_corners=ref_corners,
        )
        ImageDraw.Draw(tile).text((4, 4), f"view {view_id}: {result.views[view_id].name}", fill=(255, 255, 255))
        tiles.append(tile)
    cols = min(COLUMNS, len(tiles))
    rows = -(-len(tiles) // cols)
    tile_h = max(t.height for t in tiles)
    sheet = Image.new("RGB", (cols * TILE_WIDTH, rows * tile_h), (0, 0, 0))
    for k, tile in enumerate(tiles):
        sheet.paste(tile, ((k % cols) * TILE_WIDTH, (k // cols) * tile_h))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() in (".jpg", ".jpeg"):
        sheet.save(path, format="JPEG", quality=88)
    else:
        sheet.save(path, format="PNG")
    return overlay
