"""Microsoft 7-Scenes RGB-D frames (``frame-NNNNNN.color.jpg|png``, ``.depth.png``, ``.pose.txt``).

Real photographs with sensor depth, written as a scene with ``gt_depths/`` so that ``nr2 evaluate``
scores methods on real images:

- ``frame-NNNNNN.color.*``: the colour image (640x480);
- ``frame-NNNNNN.depth.png``: uint16 depth in millimetres, 0 = no measurement (65535 = invalid too);
- ``frame-NNNNNN.pose.txt``: 4x4 camera-to-world transform in metres (KinectFusion tracking);
- ``camera-intrinsics.txt`` (3x3 K of the colour camera) beside the frames, or K given explicitly.

Caveats that an evaluation states (see docs/MODEL.md): the depth comes from the Kinect's own depth camera
and is not registered to the colour camera (a few centimetres of misalignment near edges), and poses are
tracking estimates. Depth ranges per view are the 1st/99th percentiles of the frame's measured depth,
widened by the margin (the scene's extent is known here from its sensor, as DTU's is from its scanner);
source views are scored by baseline angle over points back-projected from the depth maps.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from mvs.check import require
from mvs.errors import CameraError, ConfigError, SceneError
from mvs.importers.calibrated_image import CalibratedImage, check_image_size
from mvs.importers.scene_writer import ImportOptions, ImportResult, SceneGeometry, write_imported_scene
from mvs.io.pfm import write_pfm
from mvs.scene import GT_DEPTH_DIR

FRAME_RE = re.compile(r"^frame-(\d+)\.color\.(jpg|jpeg|png)$", re.IGNORECASE)
INTRINSICS_FILE = "camera-intrinsics.txt"
DEPTH_SCALE = 1000.0
"""Depth PNG units per metre."""
POINTS_PER_FRAME = 1500
VISIBLE_TOLERANCE = 0.05
"""Relative depth agreement with a frame's depth map that counts a back-projected point as seen by it."""


@dataclass(frozen=True)
class Frame:
    """One RGB-D frame: its number, colour image, depth map file and (4, 4) world -> camera transform."""

    number: int
    color: Path
    depth: Path
    cam_T_world: np.ndarray


def read_matrix(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """A whitespace-separated matrix of the given shape.

    Raises:
        SceneError: unreadable, not numbers, or another shape.
    """
    try:
        values = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (OSError, ValueError) as exc:
        raise SceneError(f"{path}: cannot read a {shape[0]}x{shape[1]} matrix ({exc})") from exc
    require(values.shape == shape, SceneError, f"{path}: expected a {shape[0]}x{shape[1]} matrix, got {values.shape}")
    require(bool(np.isfinite(values).all()), SceneError, f"{path}: matrix has non-finite values")
    return values


def read_depth_png(path: Path) -> np.ndarray:
    """(H, W) float32 metres from a 7-Scenes depth PNG (0 where nothing was measured)."""
    try:
        with Image.open(path) as im:
            raw = np.asarray(im)
    except (OSError, SyntaxError, ValueError) as exc:
        raise SceneError(f"{path}: cannot read depth PNG ({exc})") from exc
    require(raw.ndim == 2 and raw.dtype in (np.uint16, np.int32, np.uint8), SceneError,
            f"{path}: expected a single-channel 16-bit depth PNG, got {raw.dtype} of shape {raw.shape}")
    depth = raw.astype(np.float32) / DEPTH_SCALE
    depth[(raw == 0) | (raw == 65535)] = 0.0
    return depth


def find_frames(src: Path, start: int = 0, stop: int | None = None, every: int = 1) -> list[Frame]:
    """Frames numbered in [start, stop) whose number is a multiple of ``every`` above ``start``, sorted.

    Raises:
        SceneError: no frame found, a frame without depth or pose, a pose that is not rigid.
    """
    require(src.is_dir(), SceneError, f"{src}: not a folder")
    require(every >= 1 and start >= 0, ConfigError, f"need every >= 1 and start >= 0, got {every}, {start}")
    frames = []
    for path in sorted(src.iterdir()):
        match = FRAME_RE.match(path.name)
        if match is None:
            continue
        number = int(match.group(1))
        if number < start or (stop is not None and number >= stop) or (number - start) % every:
            continue
        stem = path.name[: path.name.lower().index(".color.")]
        depth, pose = src / f"{stem}.depth.png", src / f"{stem}.pose.txt"
        require(depth.is_file(), SceneError, f"{path}: depth map {depth.name} is missing")
        require(pose.is_file(), SceneError, f"{path}: pose {pose.name} is missing")
        world_T_cam = read_matrix(pose, (4, 4))
        R = world_T_cam[:3, :3]
        if not (np.allclose(R @ R.T, np.eye(3), atol=1e-3) and np.allclose(world_T_cam[3], [0, 0, 0, 1])):
            raise CameraError(f"{pose}: not a rigid camera-to-world transform")
        frames.append(Frame(number, path, depth, np.linalg.inv(world_T_cam)))
    require(bool(frames), SceneError,
            f"{src}: no frame-NNNNNN.color.jpg|png frames in [{start}, {stop}) every {every}")
    return frames


def _backproject(K: np.ndarray, cam_T_world: np.ndarray, depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(P, 3) world points of up to POINTS_PER_FRAME random pixels with measured depth."""
    rows, cols = np.nonzero(depth > 0)
    pick = rng.choice(rows.size, size=min(POINTS_PER_FRAME, rows.size), replace=False)
    z = depth[rows[pick], cols[pick]].astype(np.float64)
    pix = np.stack([cols[pick] * z, rows[pick] * z, z], axis=0)
    cam = np.linalg.inv(K) @ pix
    world_T_cam = np.linalg.inv(cam_T_world)
    return (world_T_cam[:3, :3] @ cam + world_T_cam[:3, 3:4]).T


def _seen_by(K: np.ndarray, cam_T_world: np.ndarray, depth: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(P,) bool: the point projects into the frame where its measured depth agrees."""
    cam = cam_T_world[:3, :3] @ points.T + cam_T_world[:3, 3:4]
    z = cam[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (K @ cam)[:2] / z
    h, w = depth.shape
    col, row = np.round(uv[0]), np.round(uv[1])
    inside = (z > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    seen = np.zeros(points.shape[0], dtype=bool)
    idx = np.nonzero(inside)[0]
    measured = depth[row[idx].astype(int), col[idx].astype(int)]
    seen[idx] = (measured > 0) & (np.abs(measured - z[idx]) < VISIBLE_TOLERANCE * z[idx])
    return seen


def import_7scenes(
    src: str | Path,
    out_dir: str | Path,
    options: ImportOptions | None = None,
    *,
    start: int = 0,
    stop: int | None = None,
    every: int = 1,
    gt_every: int = 1,
    K: np.ndarray | None = None,
    seed: int = 0,
) -> ImportResult:
    """Convert 7-Scenes frames into a scene with ground-truth depth (``gt_depths/{id:08d}.pfm``).

    Args:
        src: the folder of frames (with ``camera-intrinsics.txt`` unless ``K`` is given).
        out_dir: the scene folder to write.
        options: size, pair and range options (the range margin defaults to 0.25).
        start, stop, every: import frames numbered start, start + every, ... below stop.
        gt_every: write ground truth for every ``gt_every``-th imported view only (the evaluated
            reference views; the others serve as sources).
        K: (3, 3) colour intrinsics, instead of ``camera-intrinsics.txt``.
        seed: seed of the points sampled for view selection.

    Raises:
        SceneError, CameraError, ConfigError: a missing or malformed file, bad options.
    """
    src, out_dir = Path(src), Path(out_dir)
    require(gt_every >= 1, ConfigError, f"gt_every must be >= 1, got {gt_every}")
    options = options or ImportOptions()
    if K is None:
        K = read_matrix(src / INTRINSICS_FILE, (3, 3))
    frames = find_frames(src, start, stop, every)
    rng = np.random.default_rng(seed)
    images, depths, points = [], [], []
    for frame in frames:
        depth = read_depth_png(frame.depth)
        h, w = depth.shape
        check_image_size(frame.color, w, h, f"{frame.depth} (depth map)")
        image = CalibratedImage(frame.color.name, frame.color, K, frame.cam_T_world, w, h)
        image.validate(str(frame.color))
        require(bool((depth > 0).any()), SceneError, f"{frame.depth}: no measured depth")
        images.append(image)
        depths.append(depth)
        points.append(_backproject(K, frame.cam_T_world, depth, rng))
    pts = np.concatenate(points)
    visible = np.stack([_seen_by(K, f.cam_T_world, d, pts) for f, d in zip(frames, depths, strict=True)])
    if options.margin is None:
        options = ImportOptions(**{**options.__dict__, "margin": 0.25})
    summary = write_imported_scene(images, SceneGeometry(points=pts, visible=visible), out_dir, options,
                          source_format="7scenes", source=str(src))
    gt_dir = out_dir / GT_DEPTH_DIR
    gt_dir.mkdir(exist_ok=True)
    for view in summary.views[::gt_every]:
        write_pfm(gt_dir / f"{view.id:08d}.pfm", depths[view.id])
    return summary
