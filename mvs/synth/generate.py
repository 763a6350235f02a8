"""Synthetic multi-view samples with exact ground truth, in memory (for training) or as a scene folder.

A sample is a function of ``(seed, kind, views, size)`` only: the seed feeds a
:class:`numpy.random.SeedSequence` whose independent child streams drive the world layout, the
camera trajectory, the lights, the sensor and the choice of points for view selection.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mvs.check import check_shape, require
from mvs.errors import ConfigError, MVSError
from mvs.io.cams import Camera
from mvs.io.pair import PairList
from mvs.synth.layouts import LAYOUTS
from mvs.synth.photo_textures import PhotoBank, apply_photo_textures
from mvs.synth.render import Light, LightRig, Renderer
from mvs.synth.sensor import auto_exposure, expose, random_sensors
from mvs.synth.shapes import rotation
from mvs.view_selection import pair_scores

KINDS = tuple(LAYOUTS)
DEFAULT_VIEWS = {"object": 10, "indoor": 8, "outdoor": 8}
DEFAULT_SIZE = (160, 128)
MAX_VIEWS = 256
SIZE_RANGE = (16, 4096)
MAX_POSE_TRIES = 30
MAX_BACKFACING = 0.002  # a view seeing more of the inside of a solid has its camera inside it
PAIR_POINTS = 4000  # surface points sampled for view selection
PAIR_DEPTH_TOLERANCE = 0.02  # relative depth agreement that counts a point as visible in a view
NUM_SRC = 10
DEPTH_MARGIN = 0.05
PHOTO_STREAM = 7  # extra SeedSequence entry of the photo-texture draws


@dataclass(frozen=True)
class SynthSample:
    """One synthetic scene, in memory.

    Attributes:
        kind: "object", "indoor" or "outdoor".
        seed: the seed it was generated from.
        images: (V, H, W, 3) uint8 sRGB, exactly as stored (JPEG views already decoded).
        cameras: V cameras; view ``i`` has id ``i``; depth ranges contain every valid GT depth.
        gt_depths: (V, H, W) float32 metric z-depth along the optical axis, 0 where no surface.
        pairs: view id -> [(source id, score), ...] by the colmap2mvsnet score.
        jpeg: view id -> encoded JPEG file, for the views stored as JPEG.
    """

    kind: str
    seed: int
    images: np.ndarray
    cameras: list[Camera]
    gt_depths: np.ndarray
    pairs: PairList
    jpeg: dict[int, bytes]

    @property
    def size(self) -> tuple[int, int]:
        """(W, H) of every view."""
        return int(self.images.shape[2]), int(self.images.shape[1])

    @property
    def view_ids(self) -> list[int]:
        return list(range(self.images.shape[0]))


def _check_request(seed: int, kind: str, views: int | None, size: tuple[int, int]) -> tuple[int, tuple[int, int]]:
    require(kind in KINDS, ConfigError, f"synth: kind must be one of {', '.join(KINDS)}, got {kind!r}")
    require(isinstance(seed, int | np.integer) and not isinstance(seed, bool) and seed >= 0, ConfigError,
            f"synth: seed must be a non-negative integer, got {seed!r}")
    views = DEFAULT_VIEWS[kind] if views is None else views
    require(isinstance(views, int | np.integer) and 2 <= views <= MAX_VIEWS, ConfigError,
            f"synth: views must be an integer in 2..{MAX_VIEWS}, got {views!r}")
    require(len(size) == 2, ConfigError, f"synth: size must be (W, H), got {size!r}")
    lo, hi = SIZE_RANGE
    require(all(isinstance(s, int | np.integer) and lo <= s <= hi for s in size), ConfigError,
            f"synth: size (W, H) must be integers in {lo}..{hi}, got {tuple(size)!r}")
    return int(views), (int(size[0]), int(size[1]))


def depth_range(depth: np.ndarray, margin: float = DEPTH_MARGIN, percentiles: tuple[float, float] = (1.0, 99.0),
                source: str = "depth") -> tuple[float, float]:
    """The depth range of a view from its ground truth.

    The 1st / 99th percentiles (the colmap2mvsnet rule) widened by a relative ``margin``, then
    widened further where needed so that it contains every valid depth with 0.1% to spare.

    Args:
        depth: (H, W) metric depth, 0 (or non-finite) where invalid.

    Returns:
        (depth_min, depth_max) with 0 < depth_min < every valid depth <= ... < depth_max.

    Raises:
        MVSError: the view has no valid depth.
    """
    check_shape(depth, "H W", "depth")
    valid = depth[np.isfinite(depth) & (depth > 0)].astype(np.float64)
    require(valid.size > 0, MVSError, f"{source}: no valid depth, cannot derive a depth range")
    lo, hi = np.percentile(valid, percentiles)
    d_min = min(lo * (1.0 - margin), valid.min() * (1.0 - 1e-3))
    d_max = max(hi * (1.0 + margin), valid.max() * (1.0 + 1e-3))
    return float(d_min), float(d_max)


def _light_rig(lights: Sequence[Light], views: int, jitter_deg: float, rng: np.random.Generator) -> LightRig:
    """The world's lights per view: fixed, or directional lights turning and dimming a little per view."""
    rig = LightRig.fixed(lights, views)
    if jitter_deg <= 0:
        return rig
    vectors, colors = rig.vectors.copy(), rig.colors.copy()
    for v in range(views):
        for li in np.nonzero(rig.directional)[0]:
            axis = rng.normal(size=3)
            turned = rotation(axis, np.radians(rng.uniform(0.0, jitter_deg))) @ vectors[v, li]
            vectors[v, li] = turned / np.linalg.norm(turned)
            colors[v, li] *= np.exp(rng.normal(0.0, 0.08))
    return LightRig(vectors, colors, rig.directional, rig.falloff)


def backproject_pixels(cam: Camera, depth: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """(N, 3) world points of pixels (rows (N,), cols (N,)) of a (H, W) depth map (pixel centres at integers)."""
    check_shape(depth, "H W", "depth")
    d = depth[rows, cols].astype(np.float64)
    pix = np.stack([cols, rows, np.ones_like(cols)], axis=0).astype(np.float64)
    cam_pts = np.linalg.solve(cam.K, pix) * d
    world_T_cam = cam.world_T_cam
    return (world_T_cam[:3, :3] @ cam_pts + world_T_cam[:3, 3:4]).T


def depth_visibility(cameras: list[Camera], depths: np.ndarray, points: np.ndarray,
                     tolerance: float = PAIR_DEPTH_TOLERANCE) -> dict[int, np.ndarray]:
    """Which points each view sees, with occlusion: the point's depth matches the GT depth at its pixel.

    Args:
        cameras: V cameras.
        depths: (V, H, W) GT depth, 0 where invalid.
        points: (N, 3) world points.

    Returns:
        view index -> (N,) bool.
    """
    sizes = check_shape(depths, "V H W", "depths")
    check_shape(points, "N 3", "points")
    H, W = sizes["H"], sizes["W"]
    out = {}
    for i, cam in enumerate(cameras):
        xyz = points @ cam.cam_T_world[:3, :3].T + cam.cam_T_world[:3, 3]
        z = xyz[:, 2]
        uvw = xyz @ cam.K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.round(uvw[:, 0] / z)
            v = np.round(uvw[:, 1] / z)
        inside = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        seen = np.zeros(len(points), dtype=bool)
        idx = np.nonzero(inside)[0]
        gt = depths[i, v[idx].astype(np.int64), u[idx].astype(np.int64)]
        seen[idx] = (gt > 0) & (np.abs(gt - z[idx]) <= tolerance * z[idx])
        out[i] = seen
    return out


def _gt_pairs(cameras: list[Camera], depths: np.ndarray, rng: np.random.Generator) -> PairList:
    """Pair list from GT surface points sampled evenly over the views."""
    V = len(cameras)
    per_view = max(1, PAIR_POINTS // V)
    points = []
    for i in range(V):
        rows, cols = np.nonzero(depths[i] > 0)
        pick = rng.choice(rows.size, size=min(per_view, rows.size), replace=False)
        points.append(backproject_pixels(cameras[i], depths[i], rows[pick], cols[pick]))
    pts = np.concatenate(points)
    visible = depth_visibility(cameras, depths, pts)
    return pair_scores(dict(enumerate(cameras)), pts, visible, num_src=min(NUM_SRC, V - 1))


def generate_sample(seed: int, kind: str = "object", views: int | None = None,
                    size: tuple[int, int] = DEFAULT_SIZE, photos: PhotoBank | None = None,
                    photo_share: float = 0.0) -> SynthSample:
    """Generate one synthetic scene in memory (nothing is written, nothing printed).

    Args:
        seed: non-negative integer; the sample is a function of (seed, kind, views, size).
        kind: "object", "indoor" or "outdoor".
        views: number of views (default: :data:`DEFAULT_VIEWS` of the kind).
        size: (W, H) of every image.
        photos: crops of real photographs; with ``photo_share`` > 0 that share of the materials (drawn
            per material by a stream of its own, so geometry, poses and lights stay those of the seed)
            becomes real photographic texture (:mod:`mvs.synth.photo_textures`, training time only).
        photo_share: probability that a material is replaced by a photo crop.

    Raises:
        ConfigError: a bad argument.
        MVSError: no camera trajectory passed the checks (coverage, no camera inside a solid, every
            view overlapping another) in :data:`MAX_POSE_TRIES` draws (not seen in practice).
    """
    views, size = _check_request(seed, kind, views, size)
    streams = np.random.SeedSequence([int(seed), KINDS.index(kind)]).spawn(5)
    layout_rng, pose_rng, light_rng, sensor_rng, pair_rng = (np.random.default_rng(s) for s in streams)
    layout = LAYOUTS[kind](layout_rng)
    world = layout.world
    if photos is not None and photo_share > 0:
        photo_rng = np.random.default_rng(np.random.SeedSequence([int(seed), KINDS.index(kind), PHOTO_STREAM]))
        world = apply_photo_textures(world, photos, photo_rng, photo_share)
    renderer = Renderer(world)
    for _ in range(MAX_POSE_TRIES):
        K, cam_T_world = layout.sample_poses(pose_rng, views, size)
        primary = renderer.primary(K, cam_T_world, size)
        coverage = (primary.depth > 0).mean(axis=(1, 2))
        if coverage.min() < layout.min_coverage or primary.backfacing.max() > MAX_BACKFACING:
            continue
        depths = primary.depth
        ranges = [depth_range(depths[i], source=f"synth view {i}") for i in range(views)]
        cameras = [Camera(K=K[i], cam_T_world=cam_T_world[i], depth_min=lo, depth_max=hi)
                   for i, (lo, hi) in enumerate(ranges)]
        pairs = _gt_pairs(cameras, depths, pair_rng)
        if all(pairs[v] for v in range(views)):  # every view overlaps another
            break
    else:
        raise MVSError(f"synth: no acceptable camera trajectory for kind={kind} seed={seed} "
                       f"after {MAX_POSE_TRIES} tries (last coverage {coverage.min():.2f})")
    rig = _light_rig(layout.world.lights, views, layout.light_jitter_deg, light_rng)
    radiance = renderer.shade(primary, rig)
    exposure = auto_exposure(radiance, key=sensor_rng.uniform(0.1, 0.22))
    sensors = random_sensors(sensor_rng, views, exposure)
    images = np.empty((views, size[1], size[0], 3), dtype=np.uint8)
    jpeg = {}
    for i, sensor in enumerate(sensors):
        images[i], encoded = expose(radiance[i], sensor, sensor_rng)
        if encoded is not None:
            jpeg[i] = encoded
    return SynthSample(kind=kind, seed=int(seed), images=images, cameras=cameras, gt_depths=depths,
                       pairs=pairs, jpeg=jpeg)
