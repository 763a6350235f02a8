"""Importers: COLMAP (text and binary), projection-matrix sets (Middlebury), Strecha ``.camera`` files.

The COLMAP fixtures are written by a small writer here, from a known ring of cameras looking at a
cloud of points, with the observations computed by projection in COLMAP's own conventions
(qvec = (w, x, y, z) of the world -> camera rotation, pixel origin at the top-left corner). An
import is right when every written MVSNet camera projects each point onto its recorded
observation (moved to the engine's pixel-centre convention) and its depth range holds the points.
"""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from mvs.errors import CameraError, ConfigError, SceneError
from mvs.importers import colmap, depth_range, projection_sets, strecha
from mvs.importers.calibrated_image import CalibratedImage
from mvs.importers.proxy_points import box_samples, frustum_samples
from mvs.importers.scene_writer import ImportOptions, resized_size
from mvs.io.cams import read_cam, scale_intrinsics
from mvs.io.pair import read_pair
from mvs.scene import load_scene
from nr2_cli.app import build_app
from nr2_cli.errors import EXIT_SCENE

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
if not DATA.is_dir():
    DATA = Path("/work/shared/data")

WIDTH, HEIGHT = 64, 48
NUM_VIEWS = 8


# ----------------------------------------------------------------------------- the known configuration


def look_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4, 4) cam_T_world of a camera at ``center`` looking at ``target``, world z up, camera y down."""
    forward = (target - center) / np.linalg.norm(target - center)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ center
    return T


def ring(num_views: int = NUM_VIEWS, radius: float = 4.0, height: float = 1.0) -> list[np.ndarray]:
    """cam_T_world of ``num_views`` cameras on a circle around the origin."""
    out = []
    for i in range(num_views):
        a = 2 * math.pi * i / num_views
        out.append(look_at(np.array([radius * math.cos(a), radius * math.sin(a), height]), np.zeros(3)))
    return out


def qvec_from_rotation(R: np.ndarray) -> np.ndarray:
    """(w, x, y, z) of a rotation matrix, w >= 0 (written independently of the importer's inverse)."""
    w = math.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    return np.array([w, x, y, z])


# Cameras in COLMAP's convention (principal point at the image centre = (W/2, H/2) with a corner origin).
MODELS = [
    ("PINHOLE", (60.0, 62.0, 32.0, 24.0)),
    ("SIMPLE_PINHOLE", (58.0, 31.0, 23.5)),
    ("SIMPLE_RADIAL", (61.0, 32.5, 24.0, 0.0)),
]


def colmap_K(model: str, params: tuple[float, ...]) -> np.ndarray:
    if model == "PINHOLE":
        fx, fy, cx, cy = params
    else:
        fx, cx, cy = params[:3]
        fy = fx
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def make_config(seed: int = 0, num_points: int = 300) -> dict:
    """Cameras, poses, points and their observations of the known configuration."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(-0.6, 0.6, size=(num_points, 3))
    poses = ring()
    images = []
    for i, cam_T_world in enumerate(poses):
        model, params = MODELS[i % len(MODELS)]
        K = colmap_K(model, params)
        cam = points @ cam_T_world[:3, :3].T + cam_T_world[:3, 3]
        uv = (cam @ K.T)[:, :2] / cam[:, 2:3]
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < WIDTH) & (uv[:, 1] >= 0) & (uv[:, 1] < HEIGHT) & (cam[:, 2] > 0)
        observed = np.flatnonzero(inside)
        images.append(
            {
                "image_id": 100 - 7 * i,  # ids unrelated to the name order
                "camera_id": i % len(MODELS) + 1,
                "name": f"img_{i:02d}.png",
                "cam_T_world": cam_T_world,
                "qvec": qvec_from_rotation(cam_T_world[:3, :3]),
                "tvec": cam_T_world[:3, 3].copy(),
                "xys": uv[observed],
                "point_rows": observed,
            }
        )
    cameras = {k + 1: (model, params) for k, (model, params) in enumerate(MODELS)}
    return {"cameras": cameras, "images": images, "points": points, "point_ids": np.arange(num_points) * 3 + 1}


def write_images(folder: Path, config: dict, seed: int = 1) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for image in config["images"]:
        pixels = rng.integers(0, 256, size=(HEIGHT, WIDTH, 3), dtype=np.uint8)
        Image.fromarray(pixels).save(folder / image["name"])


def write_colmap_text(folder: Path, config: dict) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["# Camera list with one line of data per camera:"]
    for cam_id, (model, params) in config["cameras"].items():
        lines.append(f"{cam_id} {model} {WIDTH} {HEIGHT} " + " ".join(repr(p) for p in params))
    (folder / "cameras.txt").write_text("\n".join(lines) + "\n")
    lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
    ]
    ids = config["point_ids"]
    for image in config["images"]:
        pose = " ".join(repr(float(v)) for v in (*image["qvec"], *image["tvec"]))
        lines.append(f"{image['image_id']} {pose} {image['camera_id']} {image['name']}")
        obs = [
            f"{x:.17g} {y:.17g} {ids[r]}" for (x, y), r in zip(image["xys"].tolist(), image["point_rows"], strict=True)
        ]
        obs.append("5.0 5.0 -1")  # a keypoint without a 3D point
        lines.append(" ".join(obs))
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    lines = ["# 3D point list with one line of data per point:"]
    for row, (pid, xyz) in enumerate(zip(ids, config["points"], strict=True)):
        track = [
            f"{image['image_id']} {int(np.flatnonzero(image['point_rows'] == row)[0])}"
            for image in config["images"]
            if row in image["point_rows"]
        ]
        lines.append(f"{pid} {xyz[0]:.17g} {xyz[1]:.17g} {xyz[2]:.17g} 128 64 32 0.5 " + " ".join(track))
    (folder / "points3D.txt").write_text("\n".join(lines) + "\n")


def write_colmap_binary(folder: Path, config: dict) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    out = struct.pack("<Q", len(config["cameras"]))
    for cam_id, (model, params) in config["cameras"].items():
        out += struct.pack("<iiQQ", cam_id, colmap.MODEL_IDS[model], WIDTH, HEIGHT)
        out += struct.pack(f"<{len(params)}d", *params)
    (folder / "cameras.bin").write_bytes(out)
    ids = config["point_ids"]
    out = struct.pack("<Q", len(config["images"]))
    for image in config["images"]:
        out += struct.pack("<i7di", image["image_id"], *image["qvec"], *image["tvec"], image["camera_id"])
        out += image["name"].encode() + b"\0"
        out += struct.pack("<Q", len(image["xys"]))
        for (x, y), r in zip(image["xys"], image["point_rows"], strict=True):
            out += struct.pack("<ddq", x, y, ids[r])
    (folder / "images.bin").write_bytes(out)
    out = struct.pack("<Q", len(ids))
    for row, (pid, xyz) in enumerate(zip(ids, config["points"], strict=True)):
        track = [
            (image["image_id"], int(np.flatnonzero(image["point_rows"] == row)[0]))
            for image in config["images"]
            if row in image["point_rows"]
        ]
        out += struct.pack("<Q3d3BdQ", pid, *xyz, 128, 64, 32, 0.5, len(track))
        for image_id, idx in track:
            out += struct.pack("<ii", image_id, idx)
    (folder / "points3D.bin").write_bytes(out)


@pytest.fixture()
def workspace(tmp_path: Path) -> tuple[Path, dict]:
    """An undistorted COLMAP workspace with a text model: images/ and sparse/."""
    config = make_config()
    write_images(tmp_path / "ws" / "images", config)
    write_colmap_text(tmp_path / "ws" / "sparse", config)
    return tmp_path / "ws", config


def assert_cameras_reproduce_observations(scene_dir: Path, config: dict, scale: float = 1.0) -> None:
    """Every written camera maps each observed point onto its observation (centre convention)."""
    meta = json.loads((scene_dir / "import.json").read_text())
    view_of_name = {v["name"]: v["id"] for v in meta["views"]}
    for image in config["images"]:
        view_id = view_of_name[image["name"]]
        cam = read_cam(scene_dir / "cams" / f"{view_id:08d}_cam.txt")
        pts = config["points"][image["point_rows"]]
        proj = pts @ cam.projection()[:3, :3].T + cam.projection()[:3, 3]
        uv = proj[:, :2] / proj[:, 2:3]
        expected = scale * image["xys"] - 0.5  # COLMAP corner coordinates -> pixel centres
        np.testing.assert_allclose(uv, expected, atol=1e-6 * max(1.0, 1 / scale) + 1e-6)
        z = proj[:, 2]
        assert cam.depth_min <= z.min() and z.max() <= cam.depth_max
        np.testing.assert_allclose(cam.cam_T_world, image["cam_T_world"], atol=1e-9)


# ----------------------------------------------------------------------------- COLMAP


def test_rotation_from_qvec_hand_value() -> None:
    half = math.radians(90) / 2
    R = colmap.rotation_from_qvec(np.array([math.cos(half), 0.0, 0.0, math.sin(half)]))
    np.testing.assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(colmap.rotation_from_qvec(np.array([2.0, 0, 0, 0])), np.eye(3))
    with pytest.raises(CameraError, match="quaternion"):
        colmap.rotation_from_qvec(np.zeros(4))


@pytest.mark.parametrize("writer", [write_colmap_text, write_colmap_binary], ids=["text", "binary"])
def test_read_model_round_trip(tmp_path: Path, writer) -> None:
    config = make_config()
    writer(tmp_path / "model", config)
    model = colmap.read_model(tmp_path / "model")
    assert {k: (c.model, c.params) for k, c in model.cameras.items()} == config["cameras"]
    assert len(model.images) == NUM_VIEWS
    for image in config["images"]:
        read = model.images[image["image_id"]]
        assert read.name == image["name"] and read.camera_id == image["camera_id"]
        np.testing.assert_allclose(read.cam_T_world, image["cam_T_world"], atol=1e-12)
        np.testing.assert_allclose(read.xys[: len(image["xys"])], image["xys"])
    np.testing.assert_allclose(model.points.xyz, config["points"])
    np.testing.assert_array_equal(model.points.ids, config["point_ids"])
    visible = colmap.observed_points(model, [im["name"] for im in config["images"]])
    for v, image in enumerate(config["images"]):
        np.testing.assert_array_equal(np.flatnonzero(visible[v]), image["point_rows"])


@pytest.mark.parametrize("writer", [write_colmap_text, write_colmap_binary], ids=["text", "binary"])
def test_import_colmap_reproduces_observations(tmp_path: Path, writer) -> None:
    config = make_config()
    write_images(tmp_path / "ws" / "images", config)
    writer(tmp_path / "ws" / "sparse" / "0", config)
    summary = colmap.import_colmap(tmp_path / "ws", tmp_path / "scene", ImportOptions(num_src=3))
    scene = load_scene(tmp_path / "scene")
    assert len(scene) == NUM_VIEWS and summary.depth_source == "sparse points"
    assert [v.name for v in summary.views] == sorted(im["name"] for im in config["images"])
    assert_cameras_reproduce_observations(tmp_path / "scene", config)
    # On a ring of 8, the best source views of a view are its two neighbours.
    pairs = read_pair(tmp_path / "scene" / "pair.txt")
    for ref, sources in pairs.items():
        assert {s for s, _ in sources[:2]} == {(ref + 1) % NUM_VIEWS, (ref - 1) % NUM_VIEWS}


def test_text_and_binary_imports_agree(tmp_path: Path) -> None:
    config = make_config()
    for kind, writer in (("txt", write_colmap_text), ("bin", write_colmap_binary)):
        write_images(tmp_path / kind / "images", config)
        writer(tmp_path / kind / "sparse", config)
        colmap.import_colmap(tmp_path / kind, tmp_path / f"scene_{kind}")
    for view_id in range(NUM_VIEWS):
        a = read_cam(tmp_path / "scene_txt" / "cams" / f"{view_id:08d}_cam.txt")
        b = read_cam(tmp_path / "scene_bin" / "cams" / f"{view_id:08d}_cam.txt")
        np.testing.assert_allclose(a.K, b.K)
        np.testing.assert_allclose(a.cam_T_world, b.cam_T_world, atol=1e-9)
        assert (a.depth_min, a.depth_max) == pytest.approx((b.depth_min, b.depth_max))
    assert (tmp_path / "scene_txt" / "pair.txt").read_text() == (tmp_path / "scene_bin" / "pair.txt").read_text()


def test_depth_range_is_percentiles_with_margin(workspace: tuple[Path, dict], tmp_path: Path) -> None:
    ws, config = workspace
    colmap.import_colmap(ws, tmp_path / "scene", ImportOptions(margin=0.1))
    meta = json.loads((tmp_path / "scene" / "import.json").read_text())
    for view in meta["views"]:
        image = next(im for im in config["images"] if im["name"] == view["name"])
        z = config["points"][image["point_rows"]] @ image["cam_T_world"][2, :3] + image["cam_T_world"][2, 3]
        low, high = np.percentile(z, [1, 99])
        assert view["depth_min"] == pytest.approx(0.9 * low) and view["depth_max"] == pytest.approx(1.1 * high)


def test_max_dim_downscales_images_and_keeps_cameras_consistent(workspace, tmp_path: Path) -> None:
    ws, config = workspace
    summary = colmap.import_colmap(ws, tmp_path / "scene", ImportOptions(max_dim=32))
    assert summary.scale == pytest.approx(0.5)
    for view in summary.views:
        with Image.open(tmp_path / "scene" / view.image) as im:
            assert im.size == (32, 24)
    assert_cameras_reproduce_observations(tmp_path / "scene", config, scale=0.5)


def test_resized_intrinsics_keep_the_image_centre() -> None:
    K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])  # centre of a 64x48 image
    out = scale_intrinsics(K, 0.5, 0.5)
    np.testing.assert_allclose(out, [[50, 0, 15.5], [0, 50, 11.5], [0, 0, 1]])  # centre of 32x24
    assert resized_size(3072, 2048, 1024) == (1024, 683)
    assert resized_size(640, 480, None) == (640, 480)


@pytest.mark.parametrize(
    ("model", "params", "message"),
    [
        ("OPENCV", (60.0, 60.0, 32.0, 24.0, 0.1, 0.0, 0.0, 0.0), "distorted"),
        ("SIMPLE_RADIAL", (60.0, 32.0, 24.0, 0.02), "distorted"),
        ("OPENCV_FISHEYE", (60.0, 60.0, 32.0, 24.0, 0.0, 0.0, 0.0, 0.0), "not a pinhole"),
    ],
)
def test_distorted_cameras_are_refused_with_a_hint(tmp_path: Path, model: str, params, message: str) -> None:
    config = make_config()
    config["cameras"][1] = (model, params)
    write_images(tmp_path / "ws" / "images", config)
    write_colmap_text(tmp_path / "ws" / "sparse", config)
    with pytest.raises(CameraError, match=message) as info:
        colmap.import_colmap(tmp_path / "ws", tmp_path / "scene")
    assert "image_undistorter" in str(info.value) and "cameras.txt" in str(info.value)
    assert not (tmp_path / "scene").exists()


def test_zero_distortion_is_accepted() -> None:
    cam = colmap.ColmapCamera(1, "OPENCV", 64, 48, (60.0, 60.0, 32.0, 24.0, 0.0, 0.0, 0.0, 0.0))
    np.testing.assert_allclose(colmap.intrinsics(cam, "x"), [[60, 0, 32], [0, 60, 24], [0, 0, 1]])
    tiny = colmap.ColmapCamera(1, "SIMPLE_RADIAL", 64, 48, (60.0, 32.0, 24.0, 1e-7))
    assert colmap.distortion_shift_px(tiny, colmap.intrinsics(tiny, "x")) < colmap.MAX_DISTORTION_PX


def test_malformed_text_names_file_and_line(workspace) -> None:
    ws, _ = workspace
    path = ws / "sparse" / "cameras.txt"
    lines = path.read_text().splitlines()
    lines[2] = "2 SIMPLE_PINHOLE 64 48 58.0 31.0"  # one parameter short
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(CameraError, match=r"cameras.txt:3: camera model SIMPLE_PINHOLE takes 3 parameters, got 2"):
        colmap.read_model(ws / "sparse")


def test_truncated_binary_names_the_offset(tmp_path: Path) -> None:
    write_colmap_binary(tmp_path / "model", make_config())
    data = (tmp_path / "model" / "images.bin").read_bytes()
    (tmp_path / "model" / "images.bin").write_bytes(data[:-10])
    with pytest.raises(SceneError, match=r"images.bin: truncated at byte \d+"):
        colmap.read_model(tmp_path / "model")


def test_missing_model_and_wrong_image_size(workspace, tmp_path: Path) -> None:
    ws, config = workspace
    with pytest.raises(SceneError, match="no COLMAP sparse model"):
        colmap.import_colmap(ws / "images", tmp_path / "scene")
    Image.new("RGB", (50, 40)).save(ws / "images" / config["images"][3]["name"])
    with pytest.raises(CameraError, match=r"img_03.png: image is 50x40 but its camera .* 64x48"):
        colmap.import_colmap(ws, tmp_path / "scene")


def test_destination_rules(workspace, tmp_path: Path) -> None:
    ws, _ = workspace
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    with pytest.raises(SceneError, match="not empty"):
        colmap.import_colmap(ws, tmp_path / "busy")
    assert (tmp_path / "busy" / "notes.txt").read_text() == "mine"
    colmap.import_colmap(ws, tmp_path / "scene")
    with pytest.raises(SceneError, match="--force"):
        colmap.import_colmap(ws, tmp_path / "scene")
    colmap.import_colmap(ws, tmp_path / "scene", ImportOptions(max_dim=32, overwrite=True))
    assert len(load_scene(tmp_path / "scene")) == NUM_VIEWS
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


# ----------------------------------------------------------------------------- depth ranges, proxies


def test_range_from_points_hand_value() -> None:
    points = np.stack([np.zeros(101), np.zeros(101), np.arange(1.0, 102.0)], 1)
    low, high = depth_range.range_from_points(np.eye(4), points, margin=0.25)
    assert (low, high) == pytest.approx((0.75 * 2.0, 1.25 * 100.0))
    with pytest.raises(CameraError, match="only 0 sparse points"):
        depth_range.range_from_points(np.eye(4), -points)
    with pytest.raises(ConfigError, match="margin"):
        depth_range.range_from_points(np.eye(4), points, margin=1.5)


def test_range_from_box_and_rig() -> None:
    cam_T_world = np.eye(4)
    cam_T_world[2, 3] = 3.0  # the world origin is 3 in front of the camera
    box = (np.array([-1.0, -1, -1]), np.array([1.0, 1, 1]))
    assert depth_range.range_from_box(cam_T_world, *box, margin=0.0) == pytest.approx((2.0, 4.0))
    with pytest.raises(CameraError, match="behind the camera"):
        depth_range.range_from_box(np.eye(4), *box)
    with pytest.raises(ConfigError, match="min < max"):
        depth_range.range_from_box(cam_T_world, box[1], box[0])
    center = depth_range.convergence_point(np.stack(ring()))
    np.testing.assert_allclose(center, 0.0, atol=1e-9)
    assert depth_range.range_from_rig(cam_T_world, np.zeros(3), ratio=2.0) == pytest.approx((1.5, 6.0))
    with pytest.raises(CameraError, match="parallel"):
        depth_range.convergence_point(np.stack([np.eye(4), np.eye(4)]))


def test_proxy_samples_hand_values() -> None:
    np.testing.assert_allclose(
        box_samples(np.zeros(3), np.array([2.0, 2, 4]), per_axis=2),
        [[x, y, z] for x in (0.5, 1.5) for y in (0.5, 1.5) for z in (1.0, 3.0)],
    )
    image = CalibratedImage("a", Path("a.png"), np.array([[10.0, 0, 4.5], [0, 10, 4.5], [0, 0, 1]]), np.eye(4), 10, 10)
    samples = frustum_samples([image], [(1.0, 4.0)], grid=(1, 1), depths=3)
    np.testing.assert_allclose(samples, [[0, 0, 1.0], [0, 0, 1.6], [0, 0, 4.0]])  # 1 / linspace(1, 1/4, 3)


# ----------------------------------------------------------------------------- projection sets


def write_par(folder: Path, poses: list[np.ndarray], K: np.ndarray, as_projection: bool = False) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    lines = [str(len(poses))]
    rng = np.random.default_rng(2)
    for i, cam_T_world in enumerate(poses):
        name = f"temple{i:04d}.png"
        Image.fromarray(rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)).save(folder / name)
        if as_projection:
            P = -2.5 * (K @ cam_T_world[:3])  # any non-zero scale, even negative
            values = P.reshape(-1)
        else:
            values = np.concatenate([K.reshape(-1), cam_T_world[:3, :3].reshape(-1), cam_T_world[:3, 3]])
        lines.append(name + " " + " ".join(f"{v:.17g}" for v in values))
    (folder / "temple_par.txt").write_text("\n".join(lines) + "\n")
    return folder / "temple_par.txt"


def test_decompose_projection_recovers_K_R_t() -> None:
    K = np.array([[500.0, 2.0, 320.0], [0, 480.0, 240.0], [0, 0, 1]])
    cam_T_world = ring()[3]
    for scale in (1.0, -0.01):
        K_out, T_out = projection_sets.decompose_projection(scale * (K @ cam_T_world[:3]))
        np.testing.assert_allclose(K_out, K, atol=1e-8)
        np.testing.assert_allclose(T_out, cam_T_world, atol=1e-10)
    with pytest.raises(CameraError, match="singular"):
        projection_sets.decompose_projection(np.zeros((3, 4)))


@pytest.mark.parametrize("as_projection", [False, True], ids=["KRt", "P"])
def test_import_projection_set_with_readme_box(tmp_path: Path, as_projection: bool) -> None:
    K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])
    poses = ring()
    write_par(tmp_path / "src", poses, K, as_projection)
    (tmp_path / "src" / "README.txt").write_text(
        "The (tight) bounding box for the model is\n(-0.5 -0.4 -0.3)\n(0.5 0.4 0.3)\n"
    )
    summary = projection_sets.import_projection_set(tmp_path / "src", tmp_path / "scene", ImportOptions(num_src=2))
    assert summary.depth_source == "bounding box" and not summary.warnings
    scene = load_scene(tmp_path / "scene")
    corners = depth_range.box_corners(np.array([-0.5, -0.4, -0.3]), np.array([0.5, 0.4, 0.3]))
    for view_id, view in scene.views.items():
        cam = view.camera
        np.testing.assert_allclose(cam.K, K, atol=1e-8)
        np.testing.assert_allclose(cam.cam_T_world, poses[view_id], atol=1e-9)
        z = depth_range.camera_depths(cam.cam_T_world, corners)
        assert (cam.depth_min, cam.depth_max) == pytest.approx((0.98 * z.min(), 1.02 * z.max()))
        assert {s for s in view.source_ids} == {(view_id + 1) % NUM_VIEWS, (view_id - 1) % NUM_VIEWS}


def test_projection_set_errors(tmp_path: Path) -> None:
    K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])
    path = write_par(tmp_path / "src", ring(), K)
    lines = path.read_text().splitlines()
    path.write_text("\n".join([lines[0], *lines[1:-1]]) + "\n")
    with pytest.raises(SceneError, match="says 8 images, the file has 7"):
        projection_sets.read_projection_set(path)
    path.write_text("\n".join(lines[1:3] + [lines[3].rsplit(" ", 1)[0]]) + "\n")
    with pytest.raises(SceneError, match=r"temple_par.txt:3: expected NAME and 21 numbers"):
        projection_sets.read_projection_set(path)
    bad = lines[1].split()
    bad[10:19] = ["1", "0", "0", "0", "1", "0", "0", "0", "-1"]  # a reflection
    path.write_text(" ".join(bad) + "\n" + lines[2] + "\n")
    with pytest.raises(CameraError, match="not orthonormal"):
        projection_sets.read_projection_set(path)


def test_projection_set_without_box_uses_camera_layout(tmp_path: Path) -> None:
    K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])
    write_par(tmp_path / "src", ring(), K)
    summary = projection_sets.import_projection_set(tmp_path / "src", tmp_path / "scene")
    assert summary.depth_source == "camera layout" and "--bbox" in summary.warnings[0]
    distance = math.hypot(4.0, 1.0)
    for view in summary.views:
        assert (view.depth_min, view.depth_max) == pytest.approx((distance / 2, distance * 2))


# ----------------------------------------------------------------------------- Strecha


def write_strecha(folder: Path, poses: list[np.ndarray], K: np.ndarray, distortion: str = "0 0 0") -> None:
    (folder / "images").mkdir(parents=True)
    (folder / "cams").mkdir()
    rng = np.random.default_rng(3)
    for i, cam_T_world in enumerate(poses):
        name = f"{i:04d}.jpg"
        Image.fromarray(rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)).save(folder / "images" / name)
        world_R_cam = cam_T_world[:3, :3].T
        center = -world_R_cam @ cam_T_world[:3, 3]
        rows = [" ".join(f"{v:.17g}" for v in r) for r in K]
        rows += [distortion]
        rows += [" ".join(f"{v:.17g}" for v in r) for r in world_R_cam]
        rows += [" ".join(f"{v:.17g}" for v in center), f"{WIDTH} {HEIGHT}"]
        (folder / "cams" / f"{name}.camera").write_text("\n".join(rows) + "\n")


def test_import_strecha_camera_to_world_convention(tmp_path: Path) -> None:
    K = np.array([[55.0, 0, 31.5], [0, 55.0, 23.5], [0, 0, 1]])
    poses = ring()
    write_strecha(tmp_path / "src", poses, K)
    summary = strecha.import_strecha(tmp_path / "src", tmp_path / "scene", depth_range=(3.0, 5.5))
    assert summary.depth_source == "given"
    scene = load_scene(tmp_path / "scene")
    for view_id, view in scene.views.items():
        np.testing.assert_allclose(view.camera.cam_T_world, poses[view_id], atol=1e-9)
        assert (view.camera.depth_min, view.camera.depth_max) == pytest.approx((3.0, 5.5))
        assert view.image_path.suffix == ".jpg"


def test_strecha_refuses_distortion_and_bad_lines(tmp_path: Path) -> None:
    K = np.array([[55.0, 0, 31.5], [0, 55.0, 23.5], [0, 0, 1]])
    write_strecha(tmp_path / "src", ring()[:2], K, distortion="0.05 0 0")
    with pytest.raises(CameraError, match=r"0000.jpg.camera:4: radial distortion .* not zero"):
        strecha.read_strecha(tmp_path / "src")
    path = tmp_path / "src" / "cams" / "0000.jpg.camera"
    path.write_text(path.read_text().replace("0.05 0 0", "0 0"))
    with pytest.raises(SceneError, match=r"0000.jpg.camera:4: distortion needs 3 numbers, got 2"):
        strecha.read_camera_file(path)


# ----------------------------------------------------------------------------- CLI


def test_cli_import_colmap_json(workspace, tmp_path: Path) -> None:
    ws, config = workspace
    runner = CliRunner()
    res = runner.invoke(build_app(), ["import", "colmap", str(ws), "--out", str(tmp_path / "s"), "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["source_format"] == "colmap" and len(summary["views"]) == NUM_VIEWS
    assert summary["depth_source"] == "sparse points"
    res = runner.invoke(
        build_app(),
        ["import", "middlebury", str(ws), "--out", str(tmp_path / "m")],
    )
    assert res.exit_code != 0 and isinstance(res.exception, SceneError)
    assert "*_par.txt" in str(res.exception)


def test_cli_import_bbox_and_exit_code(tmp_path: Path) -> None:
    K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])
    write_strecha(tmp_path / "src", ring(), K)
    runner = CliRunner()
    args = [
        "import",
        "strecha",
        str(tmp_path / "src"),
        "--out",
        str(tmp_path / "s"),
        "--bbox",
        "-1",
        "-1",
        "-1",
        "1",
        "1",
        "1",
    ]
    res = runner.invoke(build_app(), args)
    assert res.exit_code == 0, res.output
    assert "depth ranges from bounding box" in res.stdout and "scene written to" in res.stdout
    bad = [
        "import",
        "strecha",
        str(tmp_path / "src"),
        "--out",
        str(tmp_path / "t"),
        "--bbox",
        "1",
        "1",
        "1",
        "-1",
        "-1",
        "-1",
    ]
    res = runner.invoke(build_app(), bad)
    assert res.exit_code == 2 and "min < max" in res.output


def test_cli_error_exit_code_through_main(tmp_path: Path, monkeypatch, capsys) -> None:
    from nr2_cli import app as app_module

    monkeypatch.setattr("sys.argv", ["nr2", "import", "colmap", str(tmp_path), "--out", str(tmp_path / "s")])
    with pytest.raises(SystemExit) as exit_info:
        app_module.main()
    assert exit_info.value.code == EXIT_SCENE
    assert "no COLMAP sparse model" in capsys.readouterr().err


# ----------------------------------------------------------------------------- real data


@pytest.mark.skipif(not (DATA / "middlebury_templeSparseRing").is_dir(), reason="shared data absent")
def test_real_middlebury_temple(tmp_path: Path) -> None:
    summary = projection_sets.import_projection_set(DATA / "middlebury_templeSparseRing", tmp_path / "temple")
    assert summary.depth_source == "bounding box" and len(summary.views) == 16
    scene = load_scene(tmp_path / "temple")
    box = projection_sets.read_bounding_box(DATA / "middlebury_templeSparseRing" / "README.txt")
    assert box is not None
    corners = depth_range.box_corners(*box)
    for view in scene.views.values():
        proj = corners @ view.camera.projection()[:3, :3].T + view.camera.projection()[:3, 3]
        uv = proj[:, :2] / proj[:, 2:3]
        # The tight box projects into the 640x480 image (its corners may stick out a little).
        centre = uv.mean(0)
        assert 0 < centre[0] < 640 and 0 < centre[1] < 480
        assert 0.2 < view.camera.depth_min < view.camera.depth_max < 1.0
        assert view.source_ids


@pytest.mark.skipif(not (DATA / "strecha_fountain-P11").is_dir(), reason="shared data absent")
def test_real_strecha_fountain_downscaled(tmp_path: Path) -> None:
    summary = strecha.import_strecha(
        DATA / "strecha_fountain-P11", tmp_path / "fountain", ImportOptions(max_dim=384), depth_range=(4.0, 15.0)
    )
    assert len(summary.views) == 11 and (summary.views[0].width, summary.views[0].height) == (384, 256)
    scene = load_scene(tmp_path / "fountain")
    for view in scene.views.values():
        assert 0 < view.camera.K[0, 2] < 384 and 0 < view.camera.K[1, 2] < 256
        assert view.source_ids


# ----------------------------------------------------------------------------- montage


def test_montage_draws_the_box_where_the_cameras_project_it(tmp_path: Path) -> None:
    from mvs.importers.montage import TILE_WIDTH, write_montage

    K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])
    write_par(tmp_path / "src", ring()[:4], K)
    for image in (tmp_path / "src").glob("*.png"):
        Image.new("RGB", (WIDTH, HEIGHT)).save(image)  # black, so only the overlay has colour
    box = (np.array([-0.5, -0.4, -0.3]), np.array([0.5, 0.4, 0.3]))
    summary = projection_sets.import_projection_set(tmp_path / "src", tmp_path / "scene", box=box)
    assert write_montage(summary, tmp_path / "m.png", max_views=3) == "box"
    sheet = np.asarray(Image.open(tmp_path / "m.png"))
    assert sheet.shape[1] == 3 * TILE_WIDTH
    s = TILE_WIDTH / WIDTH
    cam = load_scene(tmp_path / "scene").camera(1)
    P = cam.projection()
    corner = depth_range.box_corners(*box)[0]
    u, v, w = P[:3, :3] @ corner + P[:3, 3]
    x, y = round((u / w + 0.5) * s - 0.5) + TILE_WIDTH, round((v / w + 0.5) * s - 0.5)  # view 1 is the 2nd tile
    patch = sheet[max(0, y - 2) : y + 3, x - 2 : x + 3].reshape(-1, 3).astype(int)
    assert (patch[:, 0] > 100).any() and (patch[:, 2] < 60).all()  # yellow edge pixels at the corner
    with pytest.raises(ConfigError, match="no points"):
        write_montage(summary, tmp_path / "p.png", overlay="points")


def test_montage_epipolar_overlay_for_a_strecha_import(tmp_path: Path) -> None:
    from mvs.importers.montage import write_montage

    K = np.array([[55.0, 0, 31.5], [0, 55.0, 23.5], [0, 0, 1]])
    write_strecha(tmp_path / "src", ring()[:3], K)
    summary = strecha.import_strecha(
        tmp_path / "src", tmp_path / "scene", ImportOptions(max_dim=32), depth_range=(3, 6)
    )
    assert (summary.views[0].width, summary.views[0].height) == (32, 24)
    np.testing.assert_allclose(load_scene(tmp_path / "scene").camera(0).K[:2, 2], [15.5, 11.5])
    assert write_montage(summary, tmp_path / "e.png") == "epipolar"
    assert Image.open(tmp_path / "e.png").size[0] > 0


def test_view_with_few_observations_falls_back_to_projected_points(tmp_path: Path) -> None:
    config = make_config()
    config["images"][2]["point_rows"] = config["images"][2]["point_rows"][:3]
    config["images"][2]["xys"] = config["images"][2]["xys"][:3]
    write_images(tmp_path / "ws" / "images", config)
    write_colmap_binary(tmp_path / "ws" / "sparse", config)
    summary = colmap.import_colmap(tmp_path / "ws", tmp_path / "scene")
    assert len(summary.warnings) == 1 and summary.warnings[0].startswith("img_02.png: observes only 3 sparse points")
    image = config["images"][2]
    z = config["points"] @ image["cam_T_world"][2, :3] + image["cam_T_world"][2, 3]
    view = summary.views[2]
    assert view.depth_min < np.percentile(z, 5) and np.percentile(z, 95) < view.depth_max
