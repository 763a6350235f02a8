"""``scripts/readme_figures.py``: the point splatter, the orbit camera and both figures of a job's results."""

from __future__ import annotations

import importlib.util
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from mvs.io.cams import read_cam
from mvs.io.pfm import read_pfm
from mvs.io.ply import read_ply, write_ply
from mvs.previews import apply_ramp, write_view_previews
from mvs.synth import generate_scene

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "readme_figures.py"


def _load_script():
    spec = importlib.util.spec_from_file_location("readme_figures", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["readme_figures"] = module  # dataclasses resolve the module by name
    spec.loader.exec_module(module)
    return module


figures = _load_script()


def _camera(width: int = 20, height: int = 10, focal: float = 10.0):
    K = np.array([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]])
    return figures.RenderCamera(K=K, cam_T_world=np.eye(4), size=(width, height))


def test_splat_keeps_the_nearest_point_of_each_pixel() -> None:
    camera = _camera()
    points = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 1.0], [0.5, 0.0, 1.0], [0.0, 0.0, -1.0]])
    colours = np.array([[0, 0, 255], [255, 0, 0], [0, 255, 0], [9, 9, 9]], dtype=np.uint8)
    for order in ([0, 1, 2, 3], [3, 2, 1, 0]):
        image = figures.splat(points[order], colours[order], camera, np.zeros(4))
        assert image.shape == (10, 20, 3)
        # (0, 0, 1) and (0, 0, 2) land on the principal point (9.5, 4.5), rounded half to even to column 10,
        # row 4: the nearer, red one wins whatever the order.
        assert tuple(image[4, 10]) == (255, 0, 0)
        # x = 0.5 at z = 1: u = 14.5, rounded to 14.
        assert tuple(image[4, 14]) == (0, 255, 0)
        # Zero radius: single pixels; the point behind the camera draws nothing.
        assert (image == figures.BACKGROUND).all(axis=2).sum() == 10 * 20 - 2
        assert not (image == 9).all(axis=2).any()


def test_splat_discs_grow_with_the_world_radius_and_shrink_with_depth() -> None:
    camera = _camera(41, 41)
    point = np.array([[0.0, 0.0, 1.0]])
    red = np.array([[255, 0, 0]], dtype=np.uint8)
    painted = [
        int((figures.splat(point * z, red, camera, np.array([0.2])) != figures.BACKGROUND).any(axis=2).sum())
        for z in (1.0, 2.0)
    ]
    # f * r / z = 2 px at z = 1 (13 pixels of a radius-2 disc), 1 px at z = 2 (5 pixels).
    assert painted == [13, 5]


def test_orbit_camera_without_turn_keeps_the_pose_and_frames_the_points(tmp_path: Path) -> None:
    scene = generate_scene(tmp_path / "s", seed=3, views=3, size=(64, 48))
    cam = read_cam(scene / "cams" / "00000000_cam.txt")
    points = read_ply(scene / "gt_points.ply").points.astype(np.float64)
    camera = figures.orbit_camera(cam, points, (200, 100), 0.0, 0.0)
    np.testing.assert_allclose(camera.cam_T_world, cam.cam_T_world, atol=1e-9)
    local = points @ camera.cam_T_world[:3, :3].T + camera.cam_T_world[:3, 3]
    u = camera.K[0, 0] * local[:, 0] / local[:, 2] + camera.K[0, 2]
    v = camera.K[1, 1] * local[:, 1] / local[:, 2] + camera.K[1, 2]
    inside = (u >= 0) & (u <= 199) & (v >= 0) & (v <= 99)
    assert inside.mean() > 0.97

    turned = figures.orbit_camera(cam, points, (200, 100), 30.0, -20.0)
    centre = np.median(points, axis=0)
    new_centre = -turned.cam_T_world[:3, :3].T @ turned.cam_T_world[:3, 3]
    assert np.linalg.norm(new_centre - centre) == pytest.approx(np.linalg.norm(cam.center - centre))
    forward_old = cam.cam_T_world[2, :3]
    forward_new = turned.cam_T_world[2, :3]
    assert np.degrees(np.arccos(np.clip(forward_old @ forward_new, -1, 1))) == pytest.approx(
        np.degrees(np.arccos(np.cos(np.radians(30)) * np.cos(np.radians(20)))), abs=1e-6
    )


def _fake_results(scene: Path, out: Path) -> Path:
    """Results as a job writes them, made of the ground truth itself (a perfect reconstruction)."""
    for pfm in sorted((scene / "gt_depths").glob("*.pfm")):
        view_id = int(pfm.stem)
        depth = read_pfm(pfm)
        cam = read_cam(scene / "cams" / f"{pfm.stem}_cam.txt")
        (out / "depths").mkdir(parents=True, exist_ok=True)
        shutil.copy(pfm, out / "depths" / pfm.name)
        write_view_previews(out, view_id, depth, np.ones_like(depth), (cam.depth_min, cam.depth_max))
    gt = read_ply(scene / "gt_points.ply")
    write_ply(out / "points.ply", gt.points[::3], gt.colours[::3])
    return out


def test_figures_of_a_perfect_reconstruction(tmp_path: Path) -> None:
    scene = generate_scene(tmp_path / "scene", seed=5, views=3, size=(64, 48))
    results = _fake_results(scene, tmp_path / "results")
    out = tmp_path / "figures"
    code = figures.main(["--scene", str(scene), "--results", str(results), "--out", str(out), "--views", "0", "1",
                         "--scale", "1", "--size", "120", "90"])  # fmt: skip
    assert code == 0
    views = np.asarray(Image.open(out / "demo_views.png").convert("RGB"))
    gap, label = figures.GAP, figures.LABEL_HEIGHT
    # Two rows of five 64x48 panels: input, GT depth, depth, confidence, error.
    assert views.shape == (gap + 2 * (label + 48 + gap), 2 * gap + 5 * 64 + 4 * gap, 3)
    error_panel = views[gap + label : gap + label + 48, gap + 4 * (64 + gap) : gap + 4 * (64 + gap) + 64]
    gt = read_pfm(scene / "gt_depths" / "00000000.pfm")
    zero = apply_ramp(np.zeros((1, 1)))[0, 0]
    assert (error_panel[gt > 0] == zero).all()  # the depth is the truth: zero error everywhere
    # The GT-depth panel equals the depth preview (same colouring, same range).
    gt_panel = views[gap + label : gap + label + 48, gap + 64 + gap : gap + 2 * 64 + gap]
    depth_panel = views[gap + label : gap + label + 48, gap + 2 * (64 + gap) : gap + 2 * (64 + gap) + 64]
    np.testing.assert_array_equal(gt_panel, depth_panel)

    cloud = np.asarray(Image.open(out / "demo_cloud.png").convert("RGB"))
    assert cloud.shape == (gap + label + 90 + gap, 2 * gap + 3 * 120 + 2 * gap, 3)
    distance_panel = cloud[gap + label : gap + label + 90, gap + 120 + gap : gap + 2 * 120 + gap].reshape(-1, 3)
    drawn = ~(distance_panel == figures.BACKGROUND).all(axis=1)
    assert drawn.sum() > 500
    assert (distance_panel[drawn] == zero).all()  # every fused point lies on the ground truth


def test_missing_previews_are_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scene = generate_scene(tmp_path / "scene", seed=5, views=3, size=(64, 48))
    results = _fake_results(scene, tmp_path / "results")
    (results / "previews" / "00000001_confidence.png").unlink()
    code = figures.main(["--scene", str(scene), "--results", str(results), "--out", str(tmp_path / "f"),
                         "--views", "0", "1"])  # fmt: skip
    assert code == 1
    assert "00000001_confidence.png is missing" in capsys.readouterr().err
    assert not (tmp_path / "f").exists()
