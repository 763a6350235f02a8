"""Views of a job's results made for looking at them (the dashboard): a decimated point cloud, the
cameras as frusta, and per-view depth error maps against the scene's ground truth.

Everything here is a pure function of stored bytes (the cloud, camera files, depth maps, the input
scene's ground truth), so the answers can carry an ETag derived from the sources' SHA-256.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvs.errors import MVSError
from mvs.io.cams import read_cam
from mvs.io.images import image_size
from mvs.io.pfm import read_pfm
from mvs.io.ply import read_ply, write_ply
from mvs.metrics.scores import resample_gt
from service.errors import StorageError

DECIMATION_SEED = 0
"""Seed of the point subset: the same cloud and budget always give the same points."""


@dataclass(frozen=True)
class Decimated:
    """A cloud reduced to a point budget.

    Attributes:
        ply: binary little-endian PLY bytes (x y z float32, red green blue uchar).
        total: points of the stored cloud.
        kept: points in ``ply`` (``min(total, budget)``).
    """

    ply: bytes
    total: int
    kept: int


def decimate_cloud(ply_bytes: bytes, max_points: int, what: str) -> Decimated:
    """At most ``max_points`` points of a PLY cloud, an unbiased random subset (fixed seed), in file order.

    A browser draws a few hundred thousand points interactively; a uniform subset keeps the cloud's
    shape and density contrasts (unlike a voxel grid, it needs no scale). Clouds without colours get grey.

    Args:
        ply_bytes: the stored PLY file.
        max_points: the budget (>= 1).
        what: names the cloud in errors.

    Raises:
        StorageError: the stored bytes are not a readable PLY cloud (names ``what`` and the reason).
    """
    with tempfile.TemporaryDirectory(prefix="nr2-cloud-") as tmp:
        src = Path(tmp) / "in.ply"
        src.write_bytes(ply_bytes)
        try:
            cloud = read_ply(src)
        except MVSError as exc:
            raise StorageError(f"{what}: {exc}") from None
        total = len(cloud)
        points = cloud.points
        colours = cloud.colours if cloud.colours is not None else np.full((total, 3), 160, dtype=np.uint8)
        if total > max_points:
            keep = np.sort(np.random.default_rng(DECIMATION_SEED).choice(total, size=max_points, replace=False))
            points, colours = points[keep], colours[keep]
        out = Path(tmp) / "out.ply"
        write_ply(out, points.astype(np.float32), np.ascontiguousarray(colours, dtype=np.uint8))
        return Decimated(out.read_bytes(), total, int(points.shape[0]))


def pfm_size(head: bytes, what: str) -> tuple[int, int]:
    """(width, height) from the first bytes of a PFM file (its header).

    Raises:
        StorageError: not a PFM header.
    """
    lines = head.split(b"\n")
    if len(lines) < 3 or lines[0].strip() not in (b"Pf", b"PF"):
        raise StorageError(f"{what}: not a PFM file")
    try:
        width, height = (int(v) for v in lines[1].split())
    except ValueError:
        raise StorageError(f"{what}: malformed PFM size line {lines[1][:40]!r}") from None
    return width, height


def camera_json(cam_text: bytes, width: int, height: int, view_id: int) -> dict:
    """One camera for drawing: intrinsics, world-to-camera transform, image size and depth range.

    Args:
        cam_text: an MVSNet camera file (at the resolution ``width`` x ``height``).

    Raises:
        StorageError: an unreadable camera file (the reader's message).
    """
    with tempfile.TemporaryDirectory(prefix="nr2-cam-") as tmp:
        path = Path(tmp) / f"{view_id:08d}_cam.txt"
        path.write_bytes(cam_text)
        try:
            cam = read_cam(path)
        except MVSError as exc:
            raise StorageError(f"camera of view {view_id}: {exc}") from None
    return {
        "view_id": view_id,
        "width": width,
        "height": height,
        "K": cam.K.tolist(),
        "cam_T_world": cam.cam_T_world.tolist(),
        "depth_min": cam.depth_min,
        "depth_max": cam.depth_max,
    }


def depth_error_map(
    depth_pfm: bytes, depth_cam: bytes, gt_pfm: bytes, scene_cam: bytes, image: bytes, image_name: str
) -> np.ndarray:
    """|depth - ground truth| in scene units at the depth map's pixels; NaN where either is missing.

    The ground truth is resampled to the depth map's pixels by nearest neighbour through the cameras,
    as ``metrics.json`` does (:func:`mvs.metrics.scores.resample_gt`). An error below 1e-9 is shown as 1e-9
    (a PNG of the map reserves 0 for "no value").

    Args:
        depth_pfm, depth_cam: the stored depth map of the view and its camera (same resolution).
        gt_pfm: the view's ground-truth depth (``gt_depths/{id:08d}.pfm`` of the input).
        scene_cam, image: the view's input camera and image (the ground truth may be at any resolution of it).
        image_name: the image's file name (its format).

    Returns:
        (H, W) float32.

    Raises:
        StorageError: a file that cannot be read (the reader's message).
    """
    with tempfile.TemporaryDirectory(prefix="nr2-error-") as tmp:
        root = Path(tmp)
        files = {"depth.pfm": depth_pfm, "depth_cam.txt": depth_cam, "gt.pfm": gt_pfm, "scene_cam.txt": scene_cam}
        files[f"image{Path(image_name).suffix.lower()}"] = image
        for name, data in files.items():
            (root / name).write_bytes(data)
        try:
            depth = read_pfm(root / "depth.pfm")
            gt = read_pfm(root / "gt.pfm")
            width, height = image_size(root / f"image{Path(image_name).suffix.lower()}")
            gt_cam = read_cam(root / "scene_cam.txt").scaled(gt.shape[1] / width, gt.shape[0] / height)
            pred_cam = read_cam(root / "depth_cam.txt")
        except MVSError as exc:
            raise StorageError(str(exc)) from None
    gt_here = resample_gt(gt, gt_cam, pred_cam, (depth.shape[1], depth.shape[0]))
    valid = np.isfinite(depth) & (depth > 0) & np.isfinite(gt_here) & (gt_here > 0)
    error = np.full(depth.shape, np.nan, dtype=np.float32)
    error[valid] = np.maximum(np.abs(depth[valid] - gt_here[valid]), 1e-9)
    return error
