"""The README's pictures of a result, from a finished job and its scene (by default the demo's).

Writes two PNGs into ``--out`` (default ``docs/images``):

- ``demo_views.png``: for each chosen view, the input image, the ground-truth depth, the predicted depth and
  confidence (the previews the pipeline wrote, ``previews/``), and the relative depth error when the
  depth maps were downloaded too (``depths/``);
- ``demo_cloud.png``: the fused cloud in its colours, the same cloud coloured by its distance to the
  ground-truth surface, and the ground-truth cloud, all from one virtual camera orbiting the scene.

The clouds are drawn by a small point splatter (numpy and Pillow, a z-buffer of discs whose pixel radius
follows each cloud's point spacing), because open3d's offscreen renderer needs a display. Run it again
after a new demo (or on any job downloaded with ``--what pointcloud,metrics,previews,depth``)::

    bash scripts/demo.sh && .venv/bin/python scripts/readme_figures.py
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d
from PIL import Image, ImageDraw, ImageFont

from mvs.errors import MVSError
from mvs.io.cams import Camera
from mvs.io.images import read_image
from mvs.io.pfm import read_pfm
from mvs.io.ply import PointCloud, read_ply
from mvs.metrics.points import nearest_distances
from mvs.previews import colorize_depth, colorize_error
from mvs.scene import load_scene

BACKGROUND = (236, 236, 236)
LABEL_HEIGHT = 22
GAP = 6
FIT_PERCENTILE = 1.0
SPACING_NEIGHBOUR = 4


@dataclass(frozen=True)
class RenderCamera:
    """A pinhole camera for splatting.

    Attributes:
        K: (3, 3) intrinsics in pixels of the render, pixel centres at integer coordinates.
        cam_T_world: (4, 4) world -> camera.
        size: (W, H) of the render in pixels.
    """

    K: np.ndarray
    cam_T_world: np.ndarray
    size: tuple[int, int]


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` radians about the unit ``axis`` (Rodrigues)."""
    a = axis / np.linalg.norm(axis)
    skew = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(angle) * skew + (1.0 - np.cos(angle)) * skew @ skew


def orbit_camera(
    view: Camera, fit_points: np.ndarray, size: tuple[int, int], yaw_deg: float, pitch_deg: float
) -> RenderCamera:
    """A camera looking at the centre of ``fit_points`` from ``view``'s position turned about that centre.

    Convention: yaw turns about the view camera's own y axis (image down), pitch about its x axis (image
    right), both through the median of ``fit_points``; focal length and principal point frame the
    ``FIT_PERCENTILE``..``100 - FIT_PERCENTILE`` percentile box of ``fit_points`` ((N, 3) world coordinates)
    as projected, with a small margin (outliers may fall outside).
    """
    centre = np.median(fit_points, axis=0)
    world_R_cam = view.cam_T_world[:3, :3].T
    turn = rotation_about(world_R_cam[:, 1], np.radians(yaw_deg)) @ rotation_about(
        world_R_cam[:, 0], np.radians(pitch_deg)
    )
    position = centre + turn @ (view.center - centre)
    new_world_R_cam = turn @ world_R_cam
    cam_T_world = np.eye(4)
    cam_T_world[:3, :3] = new_world_R_cam.T
    cam_T_world[:3, 3] = -new_world_R_cam.T @ position
    local = fit_points @ cam_T_world[:3, :3].T + cam_T_world[:3, 3]
    ahead = local[:, 2] > 1e-6
    if not ahead.any():
        raise MVSError("the virtual camera sees none of the points; use a smaller --yaw or --pitch")
    x_lo, x_hi = np.percentile(local[ahead, 0] / local[ahead, 2], [FIT_PERCENTILE, 100 - FIT_PERCENTILE])
    y_lo, y_hi = np.percentile(local[ahead, 1] / local[ahead, 2], [FIT_PERCENTILE, 100 - FIT_PERCENTILE])
    width, height = size
    focal = 0.92 * min(width / max(x_hi - x_lo, 1e-6), height / max(y_hi - y_lo, 1e-6))
    cx = (width - 1) / 2.0 - focal * (x_lo + x_hi) / 2.0
    cy = (height - 1) / 2.0 - focal * (y_lo + y_hi) / 2.0
    K = np.array([[focal, 0.0, cx], [0.0, focal, cy], [0.0, 0.0, 1.0]])
    return RenderCamera(K=K, cam_T_world=cam_T_world, size=size)


def point_spacing(points: np.ndarray, cap_percentile: float, k: int = SPACING_NEIGHBOUR) -> np.ndarray:
    """(N,) distance from each point of ``points`` ((N, 3), N > k) to its k-th nearest neighbour, capped at
    its ``cap_percentile`` percentile (an isolated point would otherwise become a large disc).

    The k-th rather than the first neighbour: clouds back-projected from pixels are sampled on slanted
    grids, denser along one direction than the other, and discs of the first distance leave gaps."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    tree = o3d.geometry.KDTreeFlann(cloud)
    spacing = np.empty(len(points))
    for i, point in enumerate(cloud.points):
        _, _, squared = tree.search_knn_vector_3d(point, k + 1)  # the first hit is the point itself
        spacing[i] = np.sqrt(squared[-1])
    return np.minimum(spacing, np.percentile(spacing, cap_percentile))


def splat(points: np.ndarray, colours: np.ndarray, camera: RenderCamera, world_radius: np.ndarray,
          max_radius_px: int = 8) -> np.ndarray:  # fmt: skip
    """Render points as opaque discs with a z-buffer.

    Args:
        points: (N, 3) world coordinates.
        colours: (N, 3) uint8.
        camera: the render camera.
        world_radius: (N,) disc radius of each point in world units; its pixel radius is
            ``f * world_radius / z``, clipped to ``[0, max_radius_px]`` (below 0.5: a single pixel).
        max_radius_px: largest disc radius in pixels.

    Returns:
        (H, W, 3) uint8 image, :data:`BACKGROUND` where no point lands.
    """
    width, height = camera.size
    local = points @ camera.cam_T_world[:3, :3].T + camera.cam_T_world[:3, 3]
    z = local[:, 2]
    ahead = z > 1e-6
    local, z, colours = local[ahead], z[ahead], colours[ahead]
    world_radius = np.broadcast_to(world_radius, ahead.shape)[ahead]
    u = camera.K[0, 0] * local[:, 0] / z + camera.K[0, 2]
    v = camera.K[1, 1] * local[:, 1] / z + camera.K[1, 2]
    radius = np.clip(camera.K[0, 0] * world_radius / z, 0.0, max_radius_px)
    pixel_idx, pixel_z, pixel_src = [], [], []
    reach = int(np.ceil(radius.max(initial=0.0)))
    for dy in range(-reach, reach + 1):
        for dx in range(-reach, reach + 1):
            inside = dx * dx + dy * dy <= np.maximum(radius, 0.5) ** 2
            px = np.round(u).astype(np.int64) + dx
            py = np.round(v).astype(np.int64) + dy
            keep = inside & (px >= 0) & (px < width) & (py >= 0) & (py < height)
            pixel_idx.append(py[keep] * width + px[keep])
            pixel_z.append(z[keep])
            pixel_src.append(np.flatnonzero(keep))
    image = np.empty((height * width, 3), dtype=np.uint8)
    image[:] = BACKGROUND
    if pixel_idx:
        idx, depth, src = np.concatenate(pixel_idx), np.concatenate(pixel_z), np.concatenate(pixel_src)
        order = np.lexsort((depth, idx))  # by pixel, nearest first
        first = np.unique(idx[order], return_index=True)[1]
        winners = order[first]
        image[idx[winners]] = colours[src[winners]]
    return image.reshape(height, width, 3)


def distance_colours(cloud: PointCloud, gt: PointCloud, max_distance: float) -> np.ndarray:
    """(N, 3) uint8: each point of ``cloud`` coloured by its distance to ``gt``, saturating at ``max_distance``."""
    distances = nearest_distances(cloud.points.astype(np.float64), gt.points.astype(np.float64))
    return colorize_error(distances[None, :], max_distance)[0]


def enlarge(rgb: np.ndarray, scale: int) -> np.ndarray:
    """(H, W, 3) -> (H*scale, W*scale, 3), nearest neighbour (keeps the pixels of small maps visible)."""
    return np.repeat(np.repeat(rgb, scale, axis=0), scale, axis=1)


def montage(rows: list[list[tuple[str, np.ndarray]]], font: ImageFont.ImageFont) -> Image.Image:
    """Labelled panels, one list per row; every panel of a row has the same size."""
    row_sizes = [(sum(p.shape[1] for _, p in row) + GAP * (len(row) - 1), row[0][1].shape[0]) for row in rows]
    width = max(w for w, _ in row_sizes) + 2 * GAP
    height = sum(h + LABEL_HEIGHT + GAP for _, h in row_sizes) + GAP
    sheet = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    y = GAP
    for row, (_, row_height) in zip(rows, row_sizes, strict=True):
        x = GAP
        for label, panel in row:
            draw.text((x + 2, y + 3), label, fill=(20, 20, 20), font=font)
            sheet.paste(Image.fromarray(panel), (x, y + LABEL_HEIGHT))
            x += panel.shape[1] + GAP
        y += row_height + LABEL_HEIGHT + GAP
    return sheet


def views_figure(
    scene_dir: Path, results: Path, view_ids: list[int], scale: int, font: ImageFont.ImageFont
) -> Image.Image:
    """Per view: image, ground-truth depth, predicted depth and confidence (previews), relative error."""
    scene = load_scene(scene_dir)
    rows = []
    for view_id in view_ids:
        if view_id not in scene.views:
            raise MVSError(f"{scene_dir}: no view {view_id}; the scene has views {sorted(scene.views)}")
        cam = scene.views[view_id].camera
        depth_preview = results / "previews" / f"{view_id:08d}_depth.png"
        confidence_preview = results / "previews" / f"{view_id:08d}_confidence.png"
        for path in (depth_preview, confidence_preview):
            if not path.is_file():
                raise MVSError(f"{path} is missing: download the job with --what pointcloud,metrics,previews,depth")
        predicted = np.asarray(Image.open(depth_preview).convert("RGB"))
        height, width = predicted.shape[:2]
        image = np.asarray(Image.fromarray(read_image(scene.views[view_id].image_path)).resize((width, height)))
        row = [(f"view {view_id}: input", image)]
        gt = None
        if scene.gt_depth_dir is not None and (scene.gt_depth_dir / f"{view_id:08d}.pfm").is_file():
            gt = read_pfm(scene.gt_depth_dir / f"{view_id:08d}.pfm")
            gt = np.asarray(Image.fromarray(gt.astype(np.float32)).resize((width, height), Image.NEAREST))
            row.append(("ground-truth depth", colorize_depth(gt, cam.depth_min, cam.depth_max)))
        row.append(("NR2-Net depth", predicted))
        row.append(("confidence", np.asarray(Image.open(confidence_preview).convert("RGB"))))
        depth_file = results / "depths" / f"{view_id:08d}.pfm"
        if gt is not None and depth_file.is_file():
            depth = read_pfm(depth_file)
            if depth.shape != gt.shape:
                raise MVSError(f"{depth_file}: {depth.shape[1]}x{depth.shape[0]} pixels, its preview {width}x{height}")
            valid = np.isfinite(gt) & (gt > 0)
            error = np.where(valid, np.abs(depth - gt) / np.where(valid, gt, 1.0), np.nan)
            row.append(("|error| / depth (0..10 %)", colorize_error(error, 0.10)))
        rows.append([(label, enlarge(panel, scale)) for label, panel in row])
    return montage(rows, font)


def cloud_figure(scene_dir: Path, results: Path, view_id: int, size: tuple[int, int], yaw: float, pitch: float,
                 font: ImageFont.ImageFont) -> Image.Image:  # fmt: skip
    """The fused cloud (its colours, its distance to the truth) and the ground-truth cloud, one viewpoint."""
    scene = load_scene(scene_dir)
    if scene.gt_points_path is None:
        raise MVSError(f"{scene_dir}: no gt_points.ply; the cloud figure compares with the ground truth")
    fused = read_ply(results / "points.ply")
    gt = read_ply(scene.gt_points_path)
    if len(fused) <= SPACING_NEIGHBOUR:
        raise MVSError(f"{results / 'points.ply'}: {len(fused)} point(s), too few to draw")
    camera = orbit_camera(scene.views[view_id].camera, gt.points.astype(np.float64), size, yaw, pitch)
    tau = None
    metrics_path = results / "metrics.json"
    if metrics_path.is_file():
        points = json.loads(metrics_path.read_text(encoding="utf-8")).get("points") or {}
        tau = points.get("tau")
    if tau is None:
        diagonal = float(np.linalg.norm(gt.points.max(axis=0) - gt.points.min(axis=0)))
        tau = 0.005 * diagonal  # the default tau of mvs.metrics.points
    fused_radius = 0.5 * point_spacing(fused.points, 90.0)  # a noisy cloud: isolated points stay small
    gt_radius = 0.75 * point_spacing(gt.points, 99.0)
    grey = np.full((len(fused), 3), 128, dtype=np.uint8)
    panels = [
        (f"fused cloud ({len(fused):,} points)",
         splat(fused.points, fused.colours if fused.colours is not None else grey, camera, fused_radius)),
        (f"distance to the truth (0..{2 * tau:.3g})",
         splat(fused.points, distance_colours(fused, gt, 2.0 * tau), camera, fused_radius)),
        (f"ground truth ({len(gt):,} points)",
         splat(gt.points, gt.colours if gt.colours is not None else np.full((len(gt), 3), 128, np.uint8), camera,
               gt_radius)),
    ]  # fmt: skip
    return montage([panels], font)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", type=Path, default=Path("out/demo/scene"), help="The job's scene folder.")
    parser.add_argument("--results", type=Path, default=Path("out/demo/results"), help="The downloaded results.")
    parser.add_argument("--out", type=Path, default=Path("docs/images"), help="Folder of the PNGs.")
    parser.add_argument("--views", type=int, nargs="+", default=[0, 2], help="Views of demo_views.png.")
    parser.add_argument("--scale", type=int, default=2, help="Enlargement of the per-view panels (nearest).")
    parser.add_argument("--size", type=int, nargs=2, default=[400, 320], metavar=("W", "H"), help="Cloud renders.")
    parser.add_argument("--yaw", type=float, default=20.0, help="Degrees the cloud camera turns from the first view.")
    parser.add_argument("--pitch", type=float, default=-25.0, help="Degrees it tilts (negative: from above).")
    args = parser.parse_args(argv)
    if args.scale < 1:
        parser.error(f"--scale must be >= 1, got {args.scale}")
    if min(args.size) < 16:
        parser.error(f"--size must be at least 16x16 pixels, got {args.size[0]}x{args.size[1]}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    font = ImageFont.load_default(size=14)
    try:
        views = views_figure(args.scene, args.results, args.views, args.scale, font)
        cloud = cloud_figure(args.scene, args.results, args.views[0], tuple(args.size), args.yaw, args.pitch, font)
    except (MVSError, OSError) as exc:
        sys.stderr.write(f"readme_figures: {exc}\n")
        return 1
    args.out.mkdir(parents=True, exist_ok=True)
    for name, sheet in (("demo_views.png", views), ("demo_cloud.png", cloud)):
        path = args.out / name
        sheet.save(path, optimize=True)
        sys.stderr.write(f"wrote {path} ({sheet.width}x{sheet.height})\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
