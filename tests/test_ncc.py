"""Plane-sweep NCC baseline: analytic textured planes, validity of samples, aggregation, scene output."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from plane_scene import plane_views, write_plane_scene

from mvs.baselines import ncc_depth, ncc_reconstruct, ncc_view
from mvs.baselines.plane_sweep_ncc import _box_mean, grayscale
from mvs.errors import ConfigError, SceneError, ShapeError
from mvs.io.cams import read_cam
from mvs.io.pfm import read_pfm
from mvs.scene import load_scene

# A stereo rig around the reference: 9 px of disparity at the plane's depth, 64 planes in [1, 4].
RIG = [(0.0, 0.0, 0.0), (-0.3, 0.0, 0.0), (0.3, 0.05, 0.0)]
YAWS = [0.0, 3.0, -3.0]


def relative_error(depth: np.ndarray, gt: np.ndarray) -> np.ndarray:
    return np.abs(depth - gt) / gt


def test_grayscale_is_rec601_luma_in_unit_range():
    image = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 255]]], dtype=np.uint8)
    np.testing.assert_allclose(grayscale(image).numpy(), [[0.299, 0.587, 0.114, 1.0]], atol=1e-6)


@pytest.mark.parametrize(("height", "width", "window"), [(9, 11, 3), (20, 17, 7), (4, 3, 5)])
def test_box_mean_matches_a_border_shrunk_average(height, width, window):
    x = torch.rand(2, 3, height, width, generator=torch.Generator().manual_seed(0))
    expected = F.avg_pool2d(x, window, stride=1, padding=window // 2, count_include_pad=False)
    torch.testing.assert_close(_box_mean(x, window), expected, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("plane_depth", [2.0, 2.07, 1.63])
def test_fronto_parallel_plane_is_recovered_within_two_percent(plane_depth):
    images, cams, gt = plane_views(RIG, YAWS, offset=plane_depth, seed=1)
    depth, confidence = ncc_depth(images[0], images[1:], cams[0], cams[1:], num_depth=64, window=7, best_k=2)
    assert depth.shape == confidence.shape == gt.shape
    assert depth.dtype == confidence.dtype == np.float32
    estimated = depth > 0
    assert estimated.mean() > 0.9  # only a corner that neither source sees is left out
    rel = relative_error(depth, gt)[estimated]
    assert (rel < 0.02).mean() > 0.95
    assert np.median(rel) < 0.006
    assert ((confidence >= 0) & (confidence <= 1)).all()
    assert np.median(confidence[estimated]) > 0.9
    assert (confidence[~estimated] == 0).all()


def test_subplane_refinement_beats_the_plane_spacing():
    # 2.07 falls between two planes (spacing about 2.5 % in depth there): without refinement the error is
    # about 1 %, the parabola brings it well below.
    images, cams, gt = plane_views(RIG, YAWS, offset=2.07, seed=2)
    args = (images[0], images[1:], cams[0], cams[1:], 64, 7, 2)
    coarse, _ = ncc_depth(*args, refine=False)
    fine, _ = ncc_depth(*args, refine=True)
    ok = (coarse > 0) & (fine > 0)
    coarse_err = np.median(relative_error(coarse, gt)[ok])
    fine_err = np.median(relative_error(fine, gt)[ok])
    assert coarse_err > 0.008
    assert fine_err < 0.5 * coarse_err


def test_slanted_plane_is_recovered():
    normal = np.array([0.35, 0.0, 1.0]) / np.linalg.norm([0.35, 0.0, 1.0])
    images, cams, gt = plane_views(RIG, YAWS, normal=tuple(normal), offset=2.0, seed=3)
    assert gt.max() / gt.min() > 1.1  # the depth really varies across the image
    depth, _ = ncc_depth(images[0], images[1:], cams[0], cams[1:], num_depth=64, window=7, best_k=2)
    rel = relative_error(depth, gt)
    assert (rel < 0.02).mean() > 0.85


def test_chunking_does_not_change_the_result():
    images, cams, _ = plane_views(RIG, YAWS, offset=2.07, seed=4)
    args = (images[0], images[1:], cams[0], cams[1:], 32, 5, 2)
    one_chunk = ncc_depth(*args, chunk_elements=32 * 64 * 48)
    per_plane = ncc_depth(*args, chunk_elements=1)
    three_planes = ncc_depth(*args, chunk_elements=3 * 64 * 48)
    for a, b in ((one_chunk, per_plane), (one_chunk, three_planes)):
        np.testing.assert_allclose(a[0], b[0], rtol=1e-6)
        np.testing.assert_allclose(a[1], b[1], atol=1e-6)


def test_invalid_samples_never_win():
    # One source 0.5 to the right: a reference pixel at column u lands at u - 30 / d in the source. Columns
    # u <= 10 leave the source at every plane (d <= 4) once the 7x7 window is counted; columns 11..29 only
    # see the far planes, so the true depth (2.0) is out of reach there and only valid planes may win.
    focal, baseline, half = 60.0, 0.5, 3
    images, cams, gt = plane_views([(0.0, 0.0, 0.0), (baseline, 0.0, 0.0)], offset=2.0, seed=5)
    depth, confidence = ncc_depth(images[0], images[1:], cams[0], cams[1:], num_depth=64, window=7, refine=False)
    columns = np.arange(depth.shape[1])

    assert (depth[:, columns <= 10] == 0).all()
    assert (confidence[:, columns <= 10] == 0).all()
    assert (depth[:, columns >= 12] > 0).all()
    # Wherever a depth won, the whole window at that depth lies inside the source image.
    u = np.broadcast_to(columns, depth.shape)
    won = depth > 0
    leftmost = u[won] - half - focal * baseline / depth[won]
    assert (leftmost >= -1e-3).all()
    # And where the true depth was reachable it was found.
    reachable = (u - half - focal * baseline / gt >= 0) & won
    assert (relative_error(depth, gt)[reachable] < 0.02).mean() > 0.95


def test_best_k_ignores_a_view_that_does_not_see_the_point():
    # Three sources; the third shows an unrelated texture (an occluder in front of the plane). Where both good
    # sources see the plane (away from the left and right borders, which leave one of them at some planes),
    # the mean of the best two scores ignores the occluder; averaging all three lets it corrupt the matching.
    rig = [(0.0, 0.0, 0.0), (-0.2, 0.0, 0.0), (0.2, 0.0, 0.0), (0.0, -0.2, 0.0)]
    images, cams, gt = plane_views(rig, offset=2.07, seed=6)
    occluder, _, _ = plane_views(rig[3:], offset=1.2, seed=99)
    sources = [images[1], images[2], occluder[0]]

    robust, _ = ncc_depth(images[0], sources, cams[0], cams[1:], num_depth=64, window=7, best_k=2)
    naive, _ = ncc_depth(images[0], sources, cams[0], cams[1:], num_depth=64, window=7, best_k=3)
    interior = np.s_[:, 12:-12]
    assert (relative_error(robust, gt)[interior] < 0.02).mean() > 0.98
    assert (relative_error(naive, gt)[interior] < 0.02).mean() < 0.8


def test_textureless_reference_has_no_confidence():
    images, cams, _ = plane_views(RIG, offset=2.0, seed=7)
    flat = np.full_like(images[0], 128)
    _, confidence = ncc_depth(flat, images[1:], cams[0], cams[1:], num_depth=16, window=7)
    assert confidence.max() < 0.05


@pytest.mark.parametrize(
    ("change", "error", "match"),
    [
        ({"src_images": []}, ConfigError, "at least one source"),
        ({"src_cams": []}, ConfigError, "1 source images but 0 source cameras"),
        ({"num_depth": 1}, ConfigError, "num_depth must be >= 2"),
        ({"window": 4}, ConfigError, "window must be odd"),
        ({"window": 1}, ConfigError, "window must be odd"),
        ({"best_k": 0}, ConfigError, "best_k must be >= 1"),
        ({"chunk_elements": 0}, ConfigError, "chunk_elements must be >= 1"),
        ({"ref_image": np.zeros((8, 8), dtype=np.uint8)}, ShapeError, "ref_image"),
        ({"ref_image": np.zeros((8, 8, 3), dtype=np.float32)}, ConfigError, "uint8"),
    ],
)
def test_bad_arguments_are_refused(change, error, match):
    images, cams, _ = plane_views(RIG[:2], size=(16, 12), focal=15.0, offset=2.0)
    kwargs = {
        "ref_image": images[0],
        "src_images": images[1:],
        "ref_cam": cams[0],
        "src_cams": cams[1:],
        "num_depth": 8,
        "window": 3,
        "best_k": 1,
    }
    kwargs.update(change)
    with pytest.raises(error, match=match):
        ncc_depth(**kwargs)


def test_ncc_reconstruct_writes_the_engine_layout(tmp_path):
    scene = load_scene(write_plane_scene(tmp_path / "scene", seed=8))
    out = tmp_path / "out"
    done = ncc_reconstruct(scene, out, num_depth=48, max_dim=64)
    assert done == [0, 1, 2]
    for view_id in done:
        depth = read_pfm(out / "depths" / f"{view_id:08d}.pfm")
        confidence = read_pfm(out / "confidence" / f"{view_id:08d}.pfm")
        cam = read_cam(out / "cams" / f"{view_id:08d}_cam.txt")
        assert depth.shape == confidence.shape == (48, 64)
        np.testing.assert_allclose(cam.K, scene.camera(view_id).K)
        assert cam.depth_min == pytest.approx(1.0) and cam.depth_max == pytest.approx(4.0)
    reference = read_pfm(out / "depths" / "00000000.pfm")
    assert (np.abs(reference - 2.0) / 2.0 < 0.02).mean() > 0.9
    # The engine's resume rule: views whose depth, confidence and camera files exist are not recomputed.
    assert ncc_reconstruct(scene, out, num_depth=48, max_dim=64) == []
    (out / "confidence" / "00000001.pfm").unlink()
    assert ncc_reconstruct(scene, out, num_depth=48, max_dim=64) == [1]
    assert ncc_reconstruct(scene, out, num_depth=48, max_dim=64, views=[2], skip_existing=False) == [2]


def test_ncc_view_follows_the_resolution_policy(tmp_path):
    scene = load_scene(write_plane_scene(tmp_path / "scene", seed=9))
    est = ncc_view(scene, 0, num_depth=32, max_dim=32, num_src=1)
    assert est.depth.shape == (24, 32)
    np.testing.assert_allclose(est.camera.K, scene.camera(0).scaled(0.5, 0.5).K)
    assert (np.abs(est.depth - 2.0) / 2.0 < 0.05).mean() > 0.8
    with pytest.raises(SceneError, match="view 7"):
        ncc_view(scene, 7)
    with pytest.raises(ConfigError, match="num_src"):
        ncc_view(scene, 0, num_src=0)
