"""Synthetic scenes: exact depth, determinism, the MVSNet layout, each kind, and the building blocks."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from mvs.errors import ConfigError, MVSError, ShapeError
from mvs.io.cams import Camera, read_cam
from mvs.io.pair import read_pair
from mvs.io.pfm import read_pfm
from mvs.io.ply import read_ply
from mvs.scene import load_scene, read_image
from mvs.synth import KINDS, generate_sample, generate_scene
from mvs.synth.cameras import camera_rays, intrinsics, look_at
from mvs.synth.generate import backproject_pixels, depth_range
from mvs.synth.noise import fbm, octave_weight, value_noise
from mvs.synth.render import Light, LightRig, Renderer, Sky, World
from mvs.synth.sensor import SensorView, expose
from mvs.synth.shapes import GeometryBuilder, box, cylinder, displaced, prism, quad, torus, uv_sphere
from mvs.synth.textures import PATTERNS, albedo, linear_to_srgb, random_material
from nr2_cli.app import COMMANDS, build_app

torch.set_num_threads(1)

SMALL = (48, 40)


@pytest.fixture(scope="module")
def object_scene(tmp_path_factory):
    """A small object scene written once for the layout tests, with its in-memory sample."""
    root = tmp_path_factory.mktemp("synth") / "object"
    generate_scene(root, seed=7, kind="object", views=4, size=(64, 48))
    return root, generate_sample(7, "object", views=4, size=(64, 48))


def _plane_world(z: float) -> World:
    """A large plane z = const facing -z (towards a camera at the origin) under one light."""
    rng = np.random.default_rng(0)
    builder = GeometryBuilder()
    plane = quad(100.0, 100.0).flipped()
    builder.add(plane, 0, np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, z], [0, 0, 0, 1.0]]))
    return World(
        geometry=builder.finish(),
        materials=(random_material(rng, 1.0, "fbm"),),
        lights=(Light(np.array([0.0, 0.0, -1.0]), np.ones(3), directional=True),),
        ambient_up=np.full(3, 0.1),
        ambient_down=np.full(3, 0.1),
        sky=Sky(np.zeros(3), np.zeros(3), np.zeros(3)),
    )


# ---- exact depth -------------------------------------------------------------------------------


def test_depth_is_z_depth_of_a_fronto_parallel_plane():
    renderer = Renderer(_plane_world(5.0))
    K = intrinsics(32, 24, 60.0)[None]
    primary = renderer.primary(K, np.eye(4)[None], (32, 24))
    # z-depth is 5 everywhere; the distance along the ray would grow towards the corners.
    np.testing.assert_allclose(primary.depth, 5.0, rtol=1e-6)
    assert np.all(primary.instance == 0)


def test_depth_of_a_sphere_centre_pixel():
    builder = GeometryBuilder()
    builder.add(uv_sphere(1.0, 64, 96), 0, np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 4.0], [0, 0, 0, 1]]))
    world = World(builder.finish(), (random_material(np.random.default_rng(1), 1.0, "uniform"),),
                  (Light(np.array([0, 0, -1.0]), np.ones(3), True),), np.zeros(3), np.zeros(3),
                  Sky(np.zeros(3), np.zeros(3), np.zeros(3)))
    K = intrinsics(33, 33, 40.0)[None]  # odd size: pixel 16 is the optical axis
    primary = Renderer(world).primary(K, np.eye(4)[None], (33, 33))
    assert primary.depth[0, 16, 16] == pytest.approx(3.0, abs=2e-3)  # tessellated sphere, nearest point
    assert primary.depth[0, 0, 0] == 0.0 and primary.instance[0, 0, 0] == -1  # corner sees the sky


def test_rays_have_unit_camera_z():
    K = intrinsics(20, 10, 50.0, 9.7, 4.2)[None]
    cam_T_world = look_at((1.0, 2.0, 3.0), (0.0, 0.0, 0.0))[None]
    u, v = np.array([0.0, 19.0, 9.7]), np.array([0.0, 9.0, 4.2])
    origins, dirs = camera_rays(K, cam_T_world, np.zeros(3, dtype=int), u, v)
    np.testing.assert_allclose(dirs @ cam_T_world[0, 2, :3], 1.0)
    np.testing.assert_allclose(origins, [[1.0, 2.0, 3.0]] * 3)
    np.testing.assert_allclose(dirs[2] / np.linalg.norm(dirs[2]), -np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0))


def test_look_at_puts_the_target_at_the_principal_point_and_up_upwards():
    cam_T_world = look_at((3.0, -2.0, 1.5), (0.0, 0.0, 0.5))
    K = intrinsics(64, 48, 55.0)
    R, t = cam_T_world[:3, :3], cam_T_world[:3, 3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    target = K @ (R @ np.array([0.0, 0.0, 0.5]) + t)
    np.testing.assert_allclose(target[:2] / target[2], [31.5, 23.5], atol=1e-9)
    above = K @ (R @ np.array([0.0, 0.0, 1.5]) + t)
    assert above[1] / above[2] < 23.5  # higher in the world = smaller row
    with pytest.raises(ConfigError):
        look_at((0, 0, 0), (0, 0, 1))  # looking straight up with z up


# ---- the whole sample --------------------------------------------------------------------------


def test_same_seed_gives_identical_files(tmp_path):
    a = generate_scene(tmp_path / "a", seed=11, kind="outdoor", views=3, size=SMALL)
    b = generate_scene(tmp_path / "b", seed=11, kind="outdoor", views=3, size=SMALL)
    files_a = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert files_a == files_b and len(files_a) == 3 * 3 + 2
    for rel in files_a:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    other = generate_sample(12, "outdoor", views=3, size=SMALL)
    assert not np.array_equal(other.images, generate_sample(11, "outdoor", views=3, size=SMALL).images)


def test_scene_loads_and_files_match_the_sample(object_scene):
    root, sample = object_scene
    scene = load_scene(root)
    assert scene.view_ids == [0, 1, 2, 3]
    assert scene.gt_depth_dir == root / "gt_depths" and scene.gt_points_path == root / "gt_points.ply"
    assert read_pair(root / "pair.txt").keys() == sample.pairs.keys()
    for vid in scene.view_ids:
        view = scene.view(vid)
        assert view.image_size == (64, 48)
        assert view.source_ids == [s for s, _ in sample.pairs[vid]] and view.source_ids
        np.testing.assert_array_equal(read_image(view.image_path), sample.images[vid])
        assert view.image_path.suffix == (".jpg" if vid in sample.jpeg else ".png")
        np.testing.assert_array_equal(read_pfm(scene.gt_depth_path(vid)), sample.gt_depths[vid])
        cam = read_cam(root / "cams" / f"{vid:08d}_cam.txt")
        np.testing.assert_allclose(cam.K, sample.cameras[vid].K, rtol=1e-8)
        np.testing.assert_allclose(cam.cam_T_world, sample.cameras[vid].cam_T_world, atol=1e-8)
    cloud = read_ply(root / "gt_points.ply")
    assert len(cloud) > 1000 and cloud.colours is not None
    # Every stored point lies on the surface: it reprojects onto view 0's or another view's GT depth.
    cam = sample.cameras[0]
    xyz = cloud.points.astype(np.float64) @ cam.cam_T_world[:3, :3].T + cam.cam_T_world[:3, 3]
    uvw = xyz @ cam.K.T
    u, v = np.round(uvw[:, 0] / uvw[:, 2]).astype(int), np.round(uvw[:, 1] / uvw[:, 2]).astype(int)
    inside = (xyz[:, 2] > 0) & (u >= 0) & (u < 64) & (v >= 0) & (v < 48)
    gt = sample.gt_depths[0][v[inside], u[inside]]
    on_surface = np.abs(gt - xyz[inside, 2]) < 0.02 * xyz[inside, 2]
    assert on_surface.mean() > 0.6


def test_gt_depth_is_consistent_between_views():
    for kind in KINDS:
        sample = generate_sample(3, kind, views=3, size=(80, 64))
        c0, c1 = sample.cameras[0], sample.cameras[1]
        d0, d1 = sample.gt_depths[0], sample.gt_depths[1]
        rows, cols = np.nonzero(d0 > 0)
        points = backproject_pixels(c0, d0, rows, cols)
        xyz = points @ c1.cam_T_world[:3, :3].T + c1.cam_T_world[:3, 3]
        uvw = xyz @ c1.K.T
        u0, v0 = np.floor(uvw[:, 0] / uvw[:, 2]).astype(int), np.floor(uvw[:, 1] / uvw[:, 2]).astype(int)
        inside = (xyz[:, 2] > 0) & (u0 >= 0) & (u0 < 79) & (v0 >= 0) & (v0 < 63)
        assert inside.mean() > 0.3, kind
        z, u0, v0 = xyz[inside, 2], u0[inside], v0[inside]
        corners = np.stack([d1[v0, u0], d1[v0, u0 + 1], d1[v0 + 1, u0], d1[v0 + 1, u0 + 1]])
        nearest = np.where(corners > 0, corners, np.inf).min(axis=0)
        agree = (corners > 0).all(axis=0) & (z >= nearest * 0.995) & (z <= corners.max(axis=0) * 1.005)
        # Occluded points are nearer in view 1; a point never lies in front of what view 1 sees there.
        behind = nearest > z * 1.005
        assert agree.mean() > 0.6, (kind, agree.mean())
        assert behind.mean() < 0.01, (kind, behind.mean())


@pytest.mark.parametrize("kind", KINDS)
def test_each_kind(kind):
    sample = generate_sample(5, kind, views=4, size=(64, 48))
    assert sample.images.shape == (4, 48, 64, 3) and sample.images.dtype == np.uint8
    assert sample.gt_depths.shape == (4, 48, 64) and sample.gt_depths.dtype == np.float32
    assert len(sample.cameras) == 4 and sample.size == (64, 48)
    assert sorted(sample.pairs) == [0, 1, 2, 3] and all(sample.pairs[v] for v in range(4))
    for vid, srcs in sample.pairs.items():
        scores = [s for _, s in srcs]
        assert scores == sorted(scores, reverse=True) and vid not in [s for s, _ in srcs]
    for i, cam in enumerate(sample.cameras):
        valid = sample.gt_depths[i][sample.gt_depths[i] > 0]
        # The depth line holds every valid GT depth of its view, with depth_min > 0.
        assert 0 < cam.depth_min < valid.min() and valid.max() < cam.depth_max
        fov = np.degrees(2 * np.arctan(0.5 * 64 / cam.K[0, 0]))
        assert 40 <= fov <= 70 and abs(cam.K[0, 2] - 31.5) < 0.03 * 64
    coverage = (sample.gt_depths > 0).mean()
    ratio = max(c.depth_max / c.depth_min for c in sample.cameras)
    assert sample.images.std() > 5  # not blank
    if kind == "object":
        assert ratio < 5 and 0.25 < coverage < 1.0  # a tight range, background without depth
    elif kind == "indoor":
        assert coverage == 1.0  # a closed room
    else:
        assert ratio > 5  # streets reach far


def test_depth_line_in_the_written_cameras(object_scene):
    root, sample = object_scene
    for vid in sample.view_ids:
        cam = read_cam(root / "cams" / f"{vid:08d}_cam.txt")
        depth = read_pfm(root / "gt_depths" / f"{vid:08d}.pfm")
        valid = depth[depth > 0]
        assert 0 < cam.depth_min < valid.min() and valid.max() < cam.depth_max
        assert cam.depth_max / cam.depth_min < 5


def test_jpeg_views_store_exactly_the_sample_images():
    for seed in range(10):
        sample = generate_sample(seed, "indoor", views=3, size=SMALL)
        if sample.jpeg:
            break
    else:
        pytest.fail("no JPEG view in 10 seeds")
    for vid, data in sample.jpeg.items():
        decoded = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
        np.testing.assert_array_equal(decoded, sample.images[vid])


def test_generation_is_fast_enough():
    import time

    start = time.process_time()
    generate_sample(2, "outdoor", views=7, size=(160, 128))
    assert time.process_time() - start < 2.0


def test_bad_requests_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="kind"):
        generate_sample(0, "underwater")
    with pytest.raises(ConfigError, match="views"):
        generate_sample(0, "object", views=1)
    with pytest.raises(ConfigError, match="size"):
        generate_sample(0, "object", size=(8, 8))
    with pytest.raises(ConfigError, match="seed"):
        generate_sample(-1, "object")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="not empty"):
        generate_scene(tmp_path / "full", seed=0, views=2, size=SMALL)
    generate_scene(tmp_path / "full", seed=0, views=2, size=SMALL, overwrite=True)
    assert (tmp_path / "full" / "notes.txt").read_text() == "mine"
    assert load_scene(tmp_path / "full").view_ids == [0, 1]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging folder left


def test_depth_range_rules():
    depth = np.zeros((4, 5), dtype=np.float32)
    with pytest.raises(MVSError, match="no valid depth"):
        depth_range(depth)
    depth[1:3, 1:4] = np.linspace(2.0, 3.0, 6).reshape(2, 3)
    lo, hi = depth_range(depth, margin=0.05)
    assert lo == pytest.approx(min(np.percentile(depth[depth > 0], 1) * 0.95, 2.0 * 0.999))
    assert hi == pytest.approx(max(np.percentile(depth[depth > 0], 99) * 1.05, 3.0 * 1.001))
    with pytest.raises(ShapeError):
        depth_range(np.ones((2, 2, 2)))


# ---- building blocks ---------------------------------------------------------------------------


def _volume(mesh) -> float:
    v, t = mesh.vertices, mesh.triangles
    return float(np.einsum("ij,ij->i", v[t[:, 0]], np.cross(v[t[:, 1]], v[t[:, 2]])).sum() / 6.0)


@pytest.mark.parametrize(
    "mesh, volume",
    [
        (box((1.0, 2.0, 3.0)), 6.0),
        (prism(2.0, 3.0, 1.0), 3.0),
        (uv_sphere(1.0, 48, 96), 4.0 / 3.0 * np.pi),
        (cylinder(0.5, 2.0, 128), np.pi * 0.25 * 2.0),
        (torus(1.0, 0.25, 128, 64), 2 * np.pi**2 * 1.0 * 0.25**2),
    ],
    ids=["box", "prism", "sphere", "cylinder", "torus"],
)
def test_closed_meshes_face_outwards_and_have_their_volume(mesh, volume):
    v, t = mesh.vertices, mesh.triangles
    face = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    assert np.all(np.einsum("ij,ij->i", face, mesh.normals[t].mean(axis=1)) > 0)  # winding agrees
    assert _volume(mesh) == pytest.approx(volume, rel=0.01)  # positive: normals point out


def test_displaced_mesh_stays_closed_and_smooth():
    base = uv_sphere(1.0, 20, 32)
    bumpy = displaced(base, 0.2, 2.0, seed=5)
    assert not np.allclose(bumpy.vertices, base.vertices)
    radii = np.linalg.norm(bumpy.vertices, axis=1)
    assert radii.min() > 0.6 and radii.max() < 1.4
    assert _volume(bumpy) > 0 and np.allclose(np.linalg.norm(bumpy.normals, axis=1), 1.0)
    with pytest.raises(ConfigError):
        displaced(base, -1.0, 1.0, seed=0)


def test_noise_is_deterministic_bounded_and_band_limited():
    pts = np.random.default_rng(0).uniform(-50, 50, (20000, 3))
    a = value_noise(pts, 3)
    assert np.array_equal(a, value_noise(pts, 3)) and not np.array_equal(a, value_noise(pts, 4))
    assert a.min() >= 0 and a.max() < 1 and abs(a.mean() - 0.5) < 0.01
    node = np.array([[3.0, -2.0, 7.0]])
    assert abs(value_noise(node, 1)[0] - value_noise(node + 1e-6, 1)[0]) < 1e-4  # continuous
    f = fbm(pts, 1, octaves=5)
    assert abs(f.std() - 0.17) < 0.02
    # Far away (footprint of 10 lattice cells) every octave is averaged out: the mean remains.
    np.testing.assert_allclose(fbm(pts, 1, octaves=5, footprint=np.full(len(pts), 10.0)), 0.5)
    assert octave_weight(4.0, np.array([1.0]))[0] == 1.0
    assert octave_weight(3.0, np.array([1.0]))[0] == 0.5
    assert octave_weight(2.0, np.array([1.0]))[0] == 0.0
    with pytest.raises(ShapeError):
        value_noise(np.zeros((3, 2)), 0)


@pytest.mark.parametrize("pattern", PATTERNS)
def test_materials_are_functions_of_the_surface_point(pattern):
    rng = np.random.default_rng(4)
    mat = random_material(rng, 0.5, pattern)
    pts = rng.uniform(-2, 2, (5000, 3))
    normals = np.tile([0.0, 0.0, 1.0], (5000, 1))
    normals[::2] = [1.0, 0.0, 0.0]
    fine = np.full(5000, 0.002)
    a = albedo(mat, pts, normals, fine)
    assert a.shape == (5000, 3) and a.dtype == np.float32 and a.min() >= 0 and a.max() <= 0.95
    np.testing.assert_array_equal(albedo(mat, pts[::-1], normals[::-1], fine[::-1]), a[::-1])  # no view state
    if pattern != "uniform":
        assert a.std(axis=0).max() > 0.005  # a visible pattern up close
    far = albedo(mat, pts, normals, np.full(5000, 50.0))
    assert far.std(axis=0).max() < 0.01  # seen from far away, all detail averages out


def test_sensor_without_noise_is_the_srgb_curve():
    radiance = np.full((6, 8, 3), 0.2, dtype=np.float32)
    sensor = SensorView(gain=1.0, white_balance=np.ones(3), vignetting=0.0, blur_sigma=0.0, shot_noise=0.0,
                        read_noise=0.0, jpeg_quality=None)
    image, encoded = expose(radiance, sensor, np.random.default_rng(0))
    assert encoded is None and image.dtype == np.uint8
    assert np.all(image == np.round(linear_to_srgb(np.float32(0.2)) * 255))
    jpeg = SensorView(1.0, np.ones(3), 0.0, 0.5, 1e-3, 1e-3, jpeg_quality=80)
    image, encoded = expose(radiance, jpeg, np.random.default_rng(0))
    assert encoded[:2] == b"\xff\xd8"
    with pytest.raises(ConfigError):
        SensorView(0.0, np.ones(3), 0.0, 0.0, 0.0, 0.0, None)


def test_point_light_casts_a_shadow():
    """A box between a point light and a plane: the plane is dark in its shadow, lit elsewhere."""
    builder = GeometryBuilder()
    builder.add(quad(20.0, 20.0), 0)  # z = 0, normal +z
    builder.add(box((1.0, 1.0, 1.0)), 0, np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 2.0], [0, 0, 0, 1]]))
    rng = np.random.default_rng(0)
    world = World(builder.finish(), (random_material(rng, 1.0, "uniform"),),
                  (Light(np.array([0.0, 0.0, 4.0]), np.full(3, 20.0), directional=False, falloff=2.0),),
                  np.zeros(3), np.zeros(3), Sky(np.zeros(3), np.zeros(3), np.zeros(3)))
    renderer = Renderer(world)
    K = intrinsics(81, 81, 60.0)
    cam_T_world = look_at((0.0, 0.0, 10.0), (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0))
    primary = renderer.primary(K[None], cam_T_world[None], (81, 81))
    radiance = renderer.shade(primary, LightRig.fixed(world.lights, 1))[0].mean(axis=2)
    plane = primary.instance[0] == 0
    rows, cols = np.nonzero(plane)
    points = backproject_pixels(Camera(K, cam_T_world, 1.0, 20.0), primary.depth[0], rows, cols)
    np.testing.assert_allclose(points[:, 2], 0.0, atol=1e-5)
    # The shadow of the box (|x|, |y| <= 0.5, z in [1.5, 2.5]) from z = 4 spans |x|, |y| <= 4 / 1.5 * 0.5.
    reach = np.abs(points[:, :2]).max(axis=1)
    shade = radiance[rows, cols]
    in_shadow, lit = (reach > 0.8) & (reach < 1.25), reach > 1.45
    assert in_shadow.sum() > 20 and lit.sum() > 100
    assert shade[in_shadow].max() == 0.0 and shade[lit].min() > 0.0


# ---- the command -------------------------------------------------------------------------------


def test_cli_synth(tmp_path):
    assert "nr2_cli.commands.synth" in COMMANDS
    out = tmp_path / "scene"
    res = CliRunner().invoke(build_app(), ["synth", str(out), "--seed", "3", "--kind", "indoor", "--views", "3",
                                           "--size", "48x40", "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["views"] == 3 and summary["size"] == [48, 40] and summary["kind"] == "indoor"
    assert load_scene(out).view_ids == [0, 1, 2]
    reference = generate_sample(3, "indoor", views=3, size=(48, 40))
    np.testing.assert_array_equal(read_pfm(out / "gt_depths" / "00000001.pfm"), reference.gt_depths[1])
    bad = CliRunner().invoke(build_app(), ["synth", str(tmp_path / "x"), "--seed", "1", "--size", "48by40"])
    assert bad.exit_code == 2 and "WIDTHxHEIGHT" in bad.output
    again = CliRunner().invoke(build_app(), ["synth", str(out), "--seed", "3"])
    assert isinstance(again.exception, ConfigError)
