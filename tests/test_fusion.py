"""Depth-map fusion: thresholds, the exact keep rule, the reprojection check, fusion of tensors and folders."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from fusion_scenes import (
    PLANE_Z,
    SPHERE_RADIUS,
    ray_cast,
    ring_scene,
    surface_samples,
    visible,
    write_ring_scene,
)

from mvs.device import resolve_device
from mvs.errors import ConfigError, SceneError, ShapeError
from mvs.fusion import FusionParams, epsilon, eta, fuse_depth_dir, fuse_views, select_pixels, tau
from mvs.fusion.cloud import oriented_normals, voxel_downsample
from mvs.fusion.consistency import reprojection_errors, source_stack
from mvs.geometry import relative_projection
from mvs.io.cams import Camera, write_cam
from mvs.io.pfm import read_pfm, write_pfm
from mvs.io.ply import read_ply
from mvs.metrics import PointMetricParams, compute_metrics, nearest_distances, point_errors
from mvs.scene import load_scene
from mvs.synth import generate_scene

PAPER = FusionParams()


def surface_distance(points: np.ndarray) -> np.ndarray:
    """(N,) distance of (N, 3) points to the nearest analytic surface (sphere or plane)."""
    to_sphere = np.abs(np.linalg.norm(points, axis=1) - SPHERE_RADIUS)
    to_plane = np.abs(points[:, 2] - PLANE_Z)
    return np.minimum(to_sphere, to_plane)


# --- thresholds -------------------------------------------------------------------------------------------


def test_thresholds_follow_the_paper_formulas():
    for mu in range(2, 11):
        assert epsilon(mu, PAPER) == pytest.approx(mu / 4)
        assert eta(mu, PAPER) == pytest.approx(mu / 1300)
        assert tau(mu, PAPER) == pytest.approx(0.6 * math.exp((mu - 10) / 8))
    assert tau(2, PAPER) == pytest.approx(0.2207276647)
    assert tau(10, PAPER) == pytest.approx(0.6)
    assert PAPER.levels() == list(range(2, 11))
    assert PAPER.mode == "nr2" and PAPER.num_src == 10


@pytest.mark.parametrize(
    "kwargs",
    [
        {"mode": "dynamic"},
        {"mu_min": 5, "mu_max": 4},
        {"mu_min": 0},
        {"eps_per_mu": 0.0},
        {"tau0": 1.5},
        {"d2hc_prob": -0.1},
        {"num_src": 0},
        {"voxel_size": -1.0},
        {"pixel_chunk": 0},
        {"fixed_min_views": 0},
    ],
)
def test_bad_params_are_refused_with_the_value(kwargs):
    with pytest.raises(ConfigError) as info:
        FusionParams(**kwargs)
    assert str(next(iter(kwargs.values()))) in str(info.value)


# --- the keep rule ----------------------------------------------------------------------------------------


def level_errors(mu: int, consistent: int, sources: int = 10) -> tuple[torch.Tensor, torch.Tensor]:
    """psi, phi (1, sources): ``consistent`` views consistent from level ``mu`` on (not below), others never."""
    psi = torch.full((1, sources), float("inf"))
    phi = torch.full((1, sources), float("inf"))
    psi[0, :consistent] = (mu - 0.5) / 4  # >= (mu - 1) / 4: inconsistent at every smaller level
    phi[0, :consistent] = (mu - 0.5) / 1300
    return psi, phi


@pytest.mark.parametrize("mu", range(2, 11))
def test_nr2_keeps_exactly_mu_views_above_tau_mu_and_drops_below(mu):
    psi, phi = level_errors(mu, consistent=mu)
    t = tau(mu, PAPER)
    keep, used = select_pixels(psi, phi, torch.tensor([t + 1e-4]), PAPER)
    assert keep.tolist() == [True]  # count >= mu (the paper's "> mu" would drop it)
    assert used[0].tolist() == [True] * mu + [False] * (10 - mu)
    keep, used = select_pixels(psi, phi, torch.tensor([t - 1e-4]), PAPER)
    assert keep.tolist() == [False]
    assert not used.any()


@pytest.mark.parametrize("mu", range(2, 11))
def test_nr2_drops_one_view_short_of_mu_even_when_certain(mu):
    psi, phi = level_errors(mu, consistent=mu - 1)
    keep, _ = select_pixels(psi, phi, torch.tensor([1.0]), PAPER)
    assert keep.tolist() == [False]


def test_thresholds_are_strict():
    psi = torch.full((1, 10), float("inf"))
    phi = torch.full((1, 10), float("inf"))
    psi[0, :2], phi[0, :2] = 0.5, 0.0  # exactly epsilon(2)
    assert not select_pixels(psi, phi, torch.tensor([1.0]), PAPER)[0].item()
    psi[0, :2] = 0.4999
    assert select_pixels(psi, phi, torch.tensor([1.0]), PAPER)[0].item()
    assert not select_pixels(psi, phi, torch.tensor([tau(2, PAPER)]), PAPER)[0].item()  # conf == tau: dropped


def test_used_views_are_those_of_the_largest_passing_level():
    # Two views consistent from level 2 on, five more from level 6 on (1.4 < mu / 4 for mu >= 6): 7 views
    # are consistent at levels 6 and 7, so with confidence 0.59 the pixel passes at 2, 6 and 7 (not 8: 7 < 8).
    psi = torch.full((1, 10), float("inf"))
    phi = torch.zeros(1, 10)
    psi[0, :2] = 0.1
    psi[0, 2:7] = 1.4
    keep, used = select_pixels(psi, phi, torch.tensor([0.59]), PAPER)  # tau(7) ~ 0.412 < 0.59 < tau(10)
    assert keep.item()
    assert used[0].tolist() == [True] * 7 + [False] * 3
    keep, used = select_pixels(psi, phi, torch.tensor([0.3]), PAPER)  # only level 2 (tau ~ 0.22) passes
    assert keep.item()
    assert used[0].tolist() == [True] * 2 + [False] * 8


def test_d2hc_uses_one_probability_threshold():
    d2hc = FusionParams(mode="d2hc")
    psi, phi = level_errors(10, consistent=10)  # tau(10) = 0.6, but d2hc asks 0.35 at every level
    assert select_pixels(psi, phi, torch.tensor([0.36]), d2hc)[0].item()
    assert not select_pixels(psi, phi, torch.tensor([0.34]), d2hc)[0].item()
    assert not select_pixels(psi, phi, torch.tensor([0.36]), PAPER)[0].item()
    psi, phi = level_errors(2, consistent=2)  # tau(2) ~ 0.22 would accept 0.3; d2hc does not
    assert select_pixels(psi, phi, torch.tensor([0.3]), PAPER)[0].item()
    assert not select_pixels(psi, phi, torch.tensor([0.3]), d2hc)[0].item()


def test_fixed_mode_uses_mvsnet_thresholds():
    fixed = FusionParams(mode="fixed")
    psi = torch.full((1, 10), float("inf"))
    phi = torch.full((1, 10), float("inf"))
    psi[0, :3], phi[0, :3] = 0.99, 0.0099
    keep, used = select_pixels(psi, phi, torch.tensor([0.81]), fixed)
    assert keep.item() and used[0, :3].all() and not used[0, 3:].any()
    assert not select_pixels(psi, phi, torch.tensor([0.79]), fixed)[0].item()
    psi[0, 2] = 1.0
    assert not select_pixels(psi, phi, torch.tensor([1.0]), fixed)[0].item()
    assert select_pixels(psi, phi, torch.tensor([1.0]), replace(fixed, fixed_min_views=2))[0].item()


def test_select_pixels_checks_shapes():
    with pytest.raises(ShapeError, match="phi"):
        select_pixels(torch.zeros(4, 3), torch.zeros(4, 2), torch.zeros(4), PAPER)


# --- the reprojection check -------------------------------------------------------------------------------


def stereo_pair(baseline: float, size: tuple[int, int] = (40, 30), f: float = 50.0) -> tuple[Camera, Camera]:
    """A reference at the origin and a source translated by ``baseline`` along x, both looking along +z."""
    width, height = size
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    src_T_world = np.eye(4)
    src_T_world[0, 3] = -baseline
    return Camera(K, np.eye(4), 1.0, 10.0), Camera(K.copy(), src_T_world, 1.0, 10.0)


def check(ref: Camera, src: Camera, uv: torch.Tensor, depth: torch.Tensor, src_depth: torch.Tensor):
    P = torch.from_numpy(relative_projection(src, ref)).float().unsqueeze(0)
    P_inv = torch.from_numpy(relative_projection(ref, src)).float().unsqueeze(0)
    return reprojection_errors(uv, depth, source_stack(src_depth.unsqueeze(0)), P, P_inv)


def test_fronto_parallel_plane_gives_hand_computed_errors():
    # Plane at depth d, source shifted by b: a source depth scaled by (1 + delta) reprojects with
    # psi = f b delta / (d (1 + delta)) and phi = delta exactly.
    f, b, d, delta = 50.0, 0.4, 4.0, 0.01
    ref, src = stereo_pair(b, f=f)
    uv = torch.tensor([[10.0, 12.0], [20.0, 15.0], [30.0, 7.0]])
    depth = torch.full((3,), d)
    psi, phi, depth_reproj = check(ref, src, uv, depth, torch.full((30, 40), d))
    assert psi.abs().max() < 1e-4 and phi.abs().max() < 1e-6
    assert torch.allclose(depth_reproj, torch.full((3, 1), d))
    psi, phi, depth_reproj = check(ref, src, uv, depth, torch.full((30, 40), d * (1 + delta)))
    assert torch.allclose(psi, torch.full((3, 1), f * b * delta / (d * (1 + delta))), atol=1e-4)
    assert torch.allclose(phi, torch.full((3, 1), delta), atol=1e-6)
    assert torch.allclose(depth_reproj, torch.full((3, 1), d * (1 + delta)), rtol=1e-6)


def test_impossible_checks_are_infinite():
    ref, src = stereo_pair(0.4)
    src_depth = torch.full((30, 40), 4.0)
    src_depth[15, 18:22] = 0.0  # a hole
    uv = torch.tensor([[2.0, 5.0], [24.5, 15.0], [20.0, 5.0]])
    # Disparity f b / d = 5 px: pixel 0 lands at u = -3, outside; pixel 1 at (19.5, 15), whose bilinear
    # neighbours are in the hole; pixel 2 at (15, 5), fine.
    psi, phi, depth_reproj = check(ref, src, uv, torch.full((3,), 4.0), src_depth)
    assert math.isinf(psi[0, 0]) and math.isinf(phi[0, 0]) and depth_reproj[0, 0] == 0
    assert math.isinf(psi[1, 0]) and math.isinf(phi[1, 0])
    assert psi[2, 0] < 1e-4


def test_points_behind_the_source_are_refused():
    ref, src = stereo_pair(0.4)
    behind = Camera(src.K, np.diag([1.0, -1.0, -1.0, 1.0]) @ src.cam_T_world, 1.0, 10.0)  # turned around
    psi, _, _ = check(ref, behind, torch.tensor([[20.0, 15.0]]), torch.tensor([4.0]), torch.full((30, 40), 4.0))
    assert math.isinf(psi[0, 0])


# --- fusion of tensors ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_scene():
    return ring_scene(views=10, width=96, height=72, num_src=6)


def test_fused_ground_truth_lies_on_the_surfaces_with_reference_colours(small_scene):
    s = small_scene
    cloud = fuse_views(s.depths, None, s.cameras, s.images, s.pairs, PAPER)
    assert len(cloud) > 0.5 * int((s.depths > 0).sum())
    assert cloud.points.dtype == np.float32 and cloud.colours.dtype == np.uint8 and cloud.normals is None
    assert surface_distance(cloud.points).max() < 0.01
    # Each point's colour is its reference pixel's: re-project it into its view and look.
    for v in (0, 5):
        pts = cloud.points[cloud.view_index == v].astype(np.float64)
        P = s.cameras[v].projection()
        uvz = pts @ P[:3, :3].T + P[:3, 3]
        u = np.round(uvz[:, 0] / uvz[:, 2]).astype(int)
        w = np.round(uvz[:, 1] / uvz[:, 2]).astype(int)
        assert np.array_equal(cloud.colours[cloud.view_index == v], s.images[v].numpy()[w, u])
    for stats in cloud.views:
        assert stats.pixels == 96 * 72 and 0 < stats.kept <= stats.valid <= stats.pixels
        assert stats.mean_confidence == 1.0 and stats.sources == 6
        assert stats.kept == int((cloud.view_index == stats.index).sum())


def test_chunking_does_not_change_the_result(small_scene):
    s = small_scene
    whole = fuse_views(s.depths, None, s.cameras, s.images, s.pairs, PAPER)
    chunked = fuse_views(s.depths, None, s.cameras, s.images, s.pairs, replace(PAPER, pixel_chunk=777))
    assert np.allclose(whole.points, chunked.points, atol=1e-6)  # batched matmuls round differently
    assert np.array_equal(whole.colours, chunked.colours)


def test_lazy_sequences_match_tensors(small_scene):
    s = small_scene
    confs = torch.full(s.depths.shape, 0.9)
    stacked = fuse_views(s.depths, confs, s.cameras, s.images, s.pairs, PAPER)
    lazy = fuse_views(s.depths, [c.numpy() for c in confs], s.cameras, list(s.images.numpy()), s.pairs, PAPER)
    assert np.array_equal(stacked.points, lazy.points)
    assert stacked.views[0].mean_confidence == pytest.approx(0.9)


def test_low_confidence_is_filtered(small_scene):
    s = small_scene
    confs = torch.ones(s.depths.shape)
    confs[:, :, : s.depths.shape[2] // 2] = 0.1  # below tau(2): the left halves must vanish
    cloud = fuse_views(s.depths, confs, s.cameras, s.images, s.pairs, PAPER)
    for v in range(len(s.cameras)):
        pts = cloud.points[cloud.view_index == v].astype(np.float64)
        P = s.cameras[v].projection()
        uvz = pts @ P[:3, :3].T + P[:3, 3]
        assert (uvz[:, 0] / uvz[:, 2] > s.depths.shape[2] // 2 - 1).all()


def corrupt(depths: torch.Tensor, share: float, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Replace ``share`` of the valid pixels by depths drawn uniformly in [1, 9]; returns depths and the mask."""
    g = torch.Generator().manual_seed(seed)
    bad = (torch.rand(depths.shape, generator=g) < share) & (depths > 0)
    noisy = torch.where(bad, 1.0 + 8.0 * torch.rand(depths.shape, generator=g), depths)
    return noisy, bad


def test_nr2_removes_corrupted_pixels_and_keeps_more_than_fixed():
    s = ring_scene(views=12, width=128, height=96, num_src=10)
    noisy, bad = corrupt(s.depths, 0.30, seed=1)
    gt = surface_samples(0.01)
    metric = PointMetricParams(tau=0.02, voxel_factor=None)
    correct = {}
    for mode in ("nr2", "fixed"):
        cloud = fuse_views(noisy, None, s.cameras, s.images, s.pairs, FusionParams(mode=mode))
        errors = point_errors(cloud.points, gt, metric)
        correct[mode] = errors.precision * errors.reconstruction_points
        if mode == "nr2":
            assert errors.precision > 0.95
            # Nearly all corrupted reference pixels are removed.
            kept_bad = sum(
                int(bad[v].reshape(-1)[torch.from_numpy(pixel_ids(s, cloud, v))].sum()) for v in range(12)
            )
            assert kept_bad < 0.01 * int(bad.sum())
    assert correct["nr2"] > correct["fixed"]


def pixel_ids(s, cloud, v: int) -> np.ndarray:
    """Flat reference-pixel indices of the points of view ``v`` (re-projected)."""
    pts = cloud.points[cloud.view_index == v].astype(np.float64)
    P = s.cameras[v].projection()
    uvz = pts @ P[:3, :3].T + P[:3, 3]
    u = np.round(uvz[:, 0] / uvz[:, 2]).astype(np.int64)
    w = np.round(uvz[:, 1] / uvz[:, 2]).astype(np.int64)
    return w * s.depths.shape[2] + u


def test_views_without_sources_contribute_nothing(small_scene):
    s = small_scene
    pairs = [[] if v == 3 else srcs for v, srcs in enumerate(s.pairs)]
    cloud = fuse_views(s.depths, None, s.cameras, s.images, pairs, PAPER)
    assert cloud.views[3].kept == 0 and cloud.views[3].sources == 0
    assert not (cloud.view_index == 3).any()


def test_bad_inputs_name_what_is_wrong(small_scene):
    s = small_scene
    with pytest.raises(SceneError, match=r"pairs\[0\]: source 0"):
        fuse_views(s.depths, None, s.cameras, s.images, [[0]] + s.pairs[1:], PAPER)
    with pytest.raises(SceneError, match="pairs: expected one source list per view"):
        fuse_views(s.depths, None, s.cameras, s.images, s.pairs[:-1], PAPER)
    with pytest.raises(ShapeError, match=r"images\[0\]"):
        fuse_views(s.depths, None, s.cameras, s.images[:, :-1], s.pairs, PAPER)
    with pytest.raises(ShapeError, match="confs"):
        fuse_views(s.depths, torch.ones(2, 5, 5), s.cameras, s.images, s.pairs, PAPER)
    with pytest.raises(SceneError, match="cameras"):
        fuse_views(s.depths, None, s.cameras[:-1], s.images, s.pairs, PAPER)


def test_device_names():
    assert resolve_device("cpu").type == "cpu"
    with pytest.raises(ConfigError, match="not a torch device"):
        resolve_device("abacus")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="CUDA is not available"):
            resolve_device("cuda")


# --- voxels and normals -----------------------------------------------------------------------------------


def test_voxel_downsample_averages_points_and_colours():
    points = np.array([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [1.5, 0.1, 0.1], [1.7, 0.1, 0.1]])
    colours = np.array([[0, 0, 0], [100, 50, 11], [10, 10, 10], [20, 30, 40]], dtype=np.uint8)
    pts, cols, views = voxel_downsample(points, colours, np.array([7, 8, 9, 9]), voxel_size=1.0)
    order = np.argsort(pts[:, 0])
    assert np.allclose(pts[order], [[0.2, 0.2, 0.2], [1.6, 0.1, 0.1]])
    assert cols[order].tolist() == [[50, 25, 6], [15, 20, 25]]
    assert views[order].tolist() == [7, 9]
    with pytest.raises(ConfigError, match="too small"):
        voxel_downsample(np.array([[0.0, 0, 0], [1e9, 0, 0]]), colours[:2], np.zeros(2), voxel_size=1e-3)


def test_normals_of_a_plane_face_the_camera():
    g = np.stack(np.meshgrid(np.linspace(0, 1, 20), np.linspace(0, 1, 20)), -1).reshape(-1, 2)
    points = np.concatenate([g, np.zeros((len(g), 1))], axis=1)
    eye = np.tile([0.5, 0.5, -3.0], (len(points), 1))  # camera below the plane
    normals = oriented_normals(points, eye, knn=8)
    assert np.allclose(normals, [0, 0, -1], atol=1e-6)


def test_fusion_with_voxels_and_normals(small_scene):
    s = small_scene
    params = replace(PAPER, voxel_size=0.05, normals=True)
    cloud = fuse_views(s.depths, None, s.cameras, s.images, s.pairs, params)
    full = fuse_views(s.depths, None, s.cameras, s.images, s.pairs, PAPER)
    assert 0 < len(cloud) < len(full) / 2
    assert cloud.normals is not None and np.allclose(np.linalg.norm(cloud.normals, axis=1), 1, atol=1e-5)
    on_plane = np.abs(cloud.points[:, 2] - PLANE_Z) < 1e-3
    on_plane &= np.linalg.norm(cloud.points[:, :2], axis=1) > 1.3  # away from the sphere's contact
    on_plane &= np.abs(cloud.points[:, :2]).max(axis=1) < 2.3  # away from the plane's edges
    assert on_plane.sum() > 50
    assert (cloud.normals[on_plane, 2] > 0.95).mean() > 0.95  # cameras are above the plane


# --- fusion of a folder -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def disk_scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("ring")
    return root, write_ring_scene(root, views=10, width=160, height=120, num_src=6)


def test_fuse_depth_dir_writes_the_cloud(disk_scene, tmp_path):
    root, s = disk_scene
    scene = load_scene(root)
    report = fuse_depth_dir(scene, root / "gt_fused_input", tmp_path, PAPER)
    cloud = read_ply(tmp_path / "points.ply")
    assert report.ply_path == tmp_path / "points.ply" and report.points == len(cloud) > 0
    assert report.missing == [] and sorted(report.views) == list(range(10))
    assert surface_distance(cloud.points).max() < 0.01
    tensors = fuse_views(s.depths, None, s.cameras, s.images, s.pairs, PAPER)
    assert np.allclose(cloud.points, tensors.points, atol=1e-5)  # cameras read back from text differ in ulps
    assert np.array_equal(cloud.colours, tensors.colours)


def test_fuse_depth_dir_with_missing_views_and_half_resolution(disk_scene, tmp_path):
    root, s = disk_scene
    depth_dir = tmp_path / "half"
    (depth_dir / "depths").mkdir(parents=True)
    (depth_dir / "confidence").mkdir()
    for v in range(10):
        if v in (2, 7):
            continue
        half = ray_cast(s.cameras[v].scaled(0.5, 0.5), 80, 60)  # exact at half resolution, no camera file
        write_pfm(depth_dir / "depths" / f"{v:08d}.pfm", half)
        write_pfm(depth_dir / "confidence" / f"{v:08d}.pfm", np.full(half.shape, 0.5, np.float32))
    report = fuse_depth_dir(load_scene(root), depth_dir, tmp_path / "out", PAPER)
    assert report.missing == [2, 7] and sorted(report.views) == [0, 1, 3, 4, 5, 6, 8, 9]
    assert all(stats.mean_confidence == pytest.approx(0.5) for stats in report.views.values())
    cloud = read_ply(tmp_path / "out" / "points.ply")
    assert len(cloud) > 0 and surface_distance(cloud.points).max() < 0.01


def test_fuse_depth_dir_refuses_bad_folders(disk_scene, tmp_path):
    root, s = disk_scene
    scene = load_scene(root)
    (tmp_path / "empty" / "depths").mkdir(parents=True)
    with pytest.raises(SceneError, match="no depth map"):
        fuse_depth_dir(scene, tmp_path / "empty", tmp_path / "o", PAPER)
    mixed = tmp_path / "mixed" / "depths"
    mixed.mkdir(parents=True)
    write_pfm(mixed / "00000000.pfm", s.depths[0].numpy())
    write_pfm(mixed / "00000001.pfm", s.depths[1].numpy()[:-1])
    with pytest.raises(SceneError, match="00000001.pfm: depth map is 160x119"):
        fuse_depth_dir(scene, tmp_path / "mixed", tmp_path / "o", PAPER)
    write_pfm(mixed / "00000001.pfm", s.depths[1].numpy())
    (tmp_path / "mixed" / "confidence").mkdir()
    write_pfm(tmp_path / "mixed" / "confidence" / "00000000.pfm", np.ones((10, 10), np.float32))
    with pytest.raises(SceneError, match="confidence map is 10x10"):
        fuse_depth_dir(scene, tmp_path / "mixed", tmp_path / "o", PAPER)


def test_fuse_depth_dir_uses_cameras_of_the_depth_folder(disk_scene, tmp_path):
    root, s = disk_scene
    depth_dir = tmp_path / "cropped"
    for sub in ("depths", "cams"):
        (depth_dir / sub).mkdir(parents=True)
    for v in range(10):  # crop 8 px off the left: only a camera file can say so
        write_pfm(depth_dir / "depths" / f"{v:08d}.pfm", np.ascontiguousarray(s.depths[v].numpy()[:, 8:]))
        write_cam(depth_dir / "cams" / f"{v:08d}_cam.txt", s.cameras[v].cropped(8, 0))
    fuse_depth_dir(load_scene(root), depth_dir, tmp_path / "out", PAPER)
    cloud = read_ply(tmp_path / "out" / "points.ply")
    assert len(cloud) > 0 and surface_distance(cloud.points).max() < 0.01


def test_missing_views_are_not_used_as_sources(disk_scene, tmp_path):
    root, s = disk_scene
    depth_dir = tmp_path / "two"
    (depth_dir / "depths").mkdir(parents=True)
    for v in (0, 1):
        write_pfm(depth_dir / "depths" / f"{v:08d}.pfm", s.depths[v].numpy())
    report = fuse_depth_dir(load_scene(root), depth_dir, tmp_path / "out", PAPER)
    assert report.views[0].sources == 1 and report.views[1].sources == 1
    assert report.points == 0  # one source cannot reach mu = 2
    assert len(read_ply(tmp_path / "out" / "points.ply")) == 0


def test_ground_truth_fusion_is_precise_and_as_complete_as_visibility_allows(disk_scene, tmp_path):
    """Issue 4's proof: precision > 0.99, recall >= share of the GT cloud seen by a view and 2 of its sources."""
    root, s = disk_scene
    scene = load_scene(root)
    report = fuse_depth_dir(scene, root / "gt_fused_input", tmp_path, PAPER)
    metrics = compute_metrics(scene, tmp_path, report, depth_dir=root / "gt_fused_input")
    assert metrics.points is not None and metrics.points.precision > 0.99  # default tau: 0.5 % of the diagonal
    assert metrics.depth is not None and metrics.depth.abs_rel == 0.0 and metrics.depth.within_1pct == 1.0

    gt = read_ply(root / "gt_points.ply").points.astype(np.float64)
    height, width = s.depths.shape[1:]
    seen = np.stack([visible(gt, cam, width, height) for cam in s.cameras])  # (V, M)
    by_three = np.zeros(len(gt), dtype=bool)
    for v, sources in enumerate(s.pairs):
        by_three |= seen[v] & (seen[sources[: PAPER.num_src]].sum(axis=0) >= 2)
    # Recall needs a tau above the spacing of the fused points, or it measures the pixel footprint rather
    # than fusion: on the plane, seen at a grazing angle, pixels are ~0.065 apart here.
    fused = read_ply(tmp_path / "points.ply").points
    errors = point_errors(fused, gt, PointMetricParams(tau=0.08, voxel_factor=None))
    assert errors.precision > 0.99
    assert 0.4 < by_three.mean() <= errors.recall
    # Stronger: almost every point seen by three views has a fused point within tau (the misses are on the
    # sphere's silhouette, where bilinear samples straddle the edge and are refused).
    found = nearest_distances(gt[by_three], fused.astype(np.float64)) < 0.08
    assert found.mean() > 0.97


def test_fused_cloud_file_round_trips(disk_scene, tmp_path):
    root, _ = disk_scene
    report = fuse_depth_dir(load_scene(root), root / "gt_fused_input", tmp_path, replace(PAPER, normals=True))
    cloud = read_ply(Path(report.ply_path))
    assert cloud.normals is not None and cloud.colours is not None and len(cloud) == report.points


def test_ground_truth_of_a_synthetic_scene_is_precise_and_complete(tmp_path):
    """The same proof on a scene of :mod:`mvs.synth` (meshes, ray cast), against its own gt_points.ply."""
    root = generate_scene(tmp_path / "synth", seed=1, kind="object", views=10, size=(160, 120))
    (tmp_path / "gt" / "depths").mkdir(parents=True)
    for path in (root / "gt_depths").iterdir():
        (tmp_path / "gt" / "depths" / path.name).write_bytes(path.read_bytes())
    scene = load_scene(root)
    report = fuse_depth_dir(scene, tmp_path / "gt", tmp_path / "out", PAPER)
    metrics = compute_metrics(scene, tmp_path / "out", report, depth_dir=tmp_path / "gt")
    assert metrics.points is not None and metrics.points.precision > 0.99

    gt = read_ply(root / "gt_points.ply").points.astype(np.float64)
    seen = []
    for v in scene.view_ids:  # seen: inside the view and within 1 % of its depth at the nearest pixel
        depth, P = read_pfm(root / "gt_depths" / f"{v:08d}.pfm"), scene.camera(v).projection()
        uvz = gt @ P[:3, :3].T + P[:3, 3]
        u, w = (np.round(uvz[:, k] / uvz[:, 2]).astype(np.int64) for k in (0, 1))
        inside = (uvz[:, 2] > 0) & (u >= 0) & (u < depth.shape[1]) & (w >= 0) & (w < depth.shape[0])
        d = np.where(inside, depth[np.clip(w, 0, depth.shape[0] - 1), np.clip(u, 0, depth.shape[1] - 1)], 0)
        seen.append(inside & (np.abs(d - uvz[:, 2]) < 0.01 * uvz[:, 2]))
    seen = dict(zip(scene.view_ids, seen, strict=True))
    by_three = np.zeros(len(gt), dtype=bool)
    for v in scene.view_ids:
        sources = sum(seen[s].astype(int) for s in scene.view(v).source_ids[: PAPER.num_src])
        by_three |= seen[v] & (sources >= 2)
    assert 0.5 < by_three.mean() <= metrics.points.recall
