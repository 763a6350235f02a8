"""Structure from motion (mvs.sfm, nr2 import images) without shared data: a synthetic scene whose cameras
are dropped, recovered by pycolmap, and compared with the true ones after a similarity alignment.

The synthetic photos (``mvs.synth``, 8 views of a textured object scene, 480x384) are re-encoded as JPEGs
carrying the true focal length in EXIF (``FocalLengthIn35mmFilm``), so the same run checks that EXIF is read.
The renderer's sensor has its principal point a few pixels off-centre and fx != fy by a fraction of a
percent, which the SIMPLE_RADIAL model does not represent: the recovered rotations absorb that as a common
tilt of about 1.5 degrees, hence the rotation bound here (the fountain benchmark, real photos, is far tighter).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from mvs.errors import CameraError, ConfigError, SfmError
from mvs.importers.colmap import import_colmap
from mvs.importers.images import SFM_FILE, SPARSE_DIR, import_images
from mvs.io.cams import read_cam
from mvs.scene import load_scene
from mvs.sfm.alignment import camera_centres, pose_errors, rotation_angle_deg, umeyama
from mvs.sfm.diagnosis import diagnose
from mvs.sfm.options import SfmOptions
from mvs.sfm.photos import FULL_FRAME_DIAGONAL_MM, exif_focal_px, list_photos
from mvs.sfm.reconstruct import PhotoStatus, SfmResult, choose_camera_mode, run_sfm
from mvs.synth import generate_scene
from nr2_cli.app import build_app
from nr2_cli.errors import EXIT_SCENE

pycolmap = pytest.importorskip("pycolmap")

SIZE = (480, 384)
VIEWS = 8
SEED = 3


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def write_jpeg_with_focal(src: Path, dst: Path, focal_px: float) -> None:
    """Re-encode ``src`` as a JPEG whose EXIF says the focal length (35 mm equivalent) of ``focal_px``."""
    with Image.open(src) as im:
        rgb = im.convert("RGB")
    diagonal = float(np.hypot(*rgb.size))
    exif = Image.Exif()
    exif.get_ifd(0x8769)[0xA405] = int(round(focal_px / diagonal * FULL_FRAME_DIAGONAL_MM))
    rgb.save(dst, format="JPEG", quality=95, exif=exif)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> dict:
    """A synthetic scene, its photos alone (EXIF focal set), and one SfM import of them."""
    root = tmp_path_factory.mktemp("sfm")
    truth = generate_scene(root / "truth", SEED, kind="object", views=VIEWS, size=SIZE)
    photos = root / "photos"
    photos.mkdir()
    focal = read_cam(truth / "cams" / "00000000_cam.txt").K[0, 0]
    for k, image in enumerate(sorted((truth / "images").iterdir())):
        write_jpeg_with_focal(image, photos / f"shot_{k:02d}.jpg", focal)
    events = []
    summary, result = import_images(photos, root / "scene", sfm=SfmOptions(max_dim=640), progress=events.append)
    return {
        "root": root,
        "truth": truth,
        "photos": photos,
        "scene": root / "scene",
        "summary": summary,
        "result": result,
        "events": events,
        "focal": focal,
    }


def _true_and_recovered(synthetic: dict) -> tuple[np.ndarray, np.ndarray]:
    summary = synthetic["summary"]
    # photo shot_k.jpg is synthetic view k; the import numbers views in name order too
    true = np.stack(
        [read_cam(synthetic["truth"] / "cams" / f"{int(v.name[5:7]):08d}_cam.txt").cam_T_world for v in summary.views]
    )
    sfm = np.stack([read_cam(synthetic["scene"] / "cams" / f"{v.id:08d}_cam.txt").cam_T_world for v in summary.views])
    return sfm, true


def test_every_synthetic_view_registers_and_poses_match_after_alignment(synthetic):
    result = synthetic["result"]
    assert result.registered == [f"shot_{k:02d}.jpg" for k in range(VIEWS)]
    assert result.unregistered == [] and len(result.parts) == 1 and result.warnings == []
    sfm, true = _true_and_recovered(synthetic)
    errors = pose_errors(sfm, true)
    assert np.median(errors.centre_relative) < 0.01, errors.centre_relative
    assert errors.centre_relative.max() < 0.02, errors.centre_relative
    assert np.median(errors.rotation_deg) < 2.5, errors.rotation_deg
    # the angle between two cameras is blind to a common tilt (R_i -> D R_i conjugates R_i R_j^T): tight
    for i in range(VIEWS):
        for j in range(i + 1, VIEWS):
            angle_sfm = rotation_angle_deg(sfm[i, :3, :3] @ sfm[j, :3, :3].T)
            angle_true = rotation_angle_deg(true[i, :3, :3] @ true[j, :3, :3].T)
            assert abs(angle_sfm - angle_true) < 0.3, (i, j, angle_sfm, angle_true)


def test_exif_focal_is_the_starting_value_and_focal_is_recovered(synthetic):
    result = synthetic["result"]
    assert result.exif_focal == [f"shot_{k:02d}.jpg" for k in range(VIEWS)]
    assert result.camera_mode == "single"
    K = read_cam(synthetic["scene"] / "cams" / "00000000_cam.txt").K
    assert abs(K[0, 0] / synthetic["focal"] - 1) < 0.03


def test_imported_scene_is_valid_with_ranges_pairs_and_a_rereadable_sparse_model(synthetic, tmp_path):
    scene_dir = synthetic["scene"]
    scene = load_scene(scene_dir)
    assert len(scene.views) == VIEWS
    summary = synthetic["summary"]
    assert summary.source_format == "images" and summary.depth_source == "sparse points"
    # every view has sources from the co-visibility score, all its ranges are positive and ordered
    assert all(len(srcs) >= 3 for srcs in summary.pairs.values())
    assert all(0 < v.depth_min < v.depth_max for v in summary.views)
    report = json.loads((scene_dir / SFM_FILE).read_text())
    assert report["registered"] == VIEWS and len(report["per_photo"]) == VIEWS
    again = import_colmap(scene_dir, tmp_path / "again")  # sparse/ + images/ of the scene itself
    for a, b in zip(again.views, summary.views, strict=True):
        assert a.name == Path(b.image).name
        np.testing.assert_allclose(
            read_cam(tmp_path / "again" / "cams" / f"{a.id:08d}_cam.txt").cam_T_world,
            read_cam(scene_dir / "cams" / f"{b.id:08d}_cam.txt").cam_T_world,
            atol=1e-6,
        )
    assert (scene_dir / SPARSE_DIR / "points3D.bin").is_file()


def test_progress_reports_features_matching_and_registration(synthetic):
    events = synthetic["events"]
    steps = [e.step for e in events]
    assert steps.index("features") < steps.index("matching") < steps.index("mapping") < steps.index("undistortion")
    assert sum(e.step == "features" for e in events) == VIEWS
    fractions = [e.fraction for e in events]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    assert any("registered" in e.message for e in events)


def test_noise_photos_fail_naming_the_photos(tmp_path):
    rng = np.random.default_rng(0)
    for k in range(4):
        Image.fromarray(rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)).save(tmp_path / f"noise{k}.png")
    with pytest.raises(SfmError) as info:
        run_sfm(tmp_path, tmp_path / "work", SfmOptions(max_dim=None))
    message = str(info.value)
    assert "registered fewer than 3 of 4 photos" in message
    assert all(f"noise{k}.png" in message for k in range(4))


def test_cli_import_images_on_a_plain_folder(synthetic, tmp_path):
    photos = tmp_path / "few"
    photos.mkdir()
    for path in sorted(synthetic["photos"].iterdir())[:5]:
        shutil.copy(path, photos / path.name)
    out = tmp_path / "scene"
    runner = CliRunner()
    res = runner.invoke(
        build_app(),
        [
            "import",
            "images",
            str(photos),
            "--out",
            str(out),
            "--max-dim",
            "640",
            "--matcher",
            "sequential",
            "--overlap",
            "3",
            "--json",
            "--montage",
            str(tmp_path / "m.png"),
        ],
    )
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout[res.stdout.index("{") :])
    assert data["source_format"] == "images" and len(data["views"]) == 5
    assert (tmp_path / "m.png").is_file()


def test_cli_import_images_error_exit_code(tmp_path, monkeypatch, capsys):
    from nr2_cli import app as app_module

    monkeypatch.setattr(
        "sys.argv", ["nr2", "import", "images", str(tmp_path / "nothing"), "--out", str(tmp_path / "x")]
    )
    with pytest.raises(SystemExit) as exit_info:
        app_module.main()
    assert exit_info.value.code == EXIT_SCENE
    err = capsys.readouterr().err
    assert "structure from motion failed" in err and "not a folder of photos" in err


# ----------------------------------------------------------------------------- no pycolmap run below


def test_list_photos_refuses_too_few_bad_names_and_unreadable_files(tmp_path):
    Image.new("RGB", (32, 24)).save(tmp_path / "a.jpg")
    Image.new("RGB", (32, 24)).save(tmp_path / "b.png")
    with pytest.raises(SfmError, match="found 2 JPEG/PNG photo"):
        list_photos(tmp_path)
    Image.new("RGB", (32, 24)).save(tmp_path / "c d.jpg")
    with pytest.raises(SfmError, match="c d.jpg"):
        list_photos(tmp_path)
    (tmp_path / "c d.jpg").unlink()
    (tmp_path / "c.jpg").write_text("not a jpeg")
    with pytest.raises(SfmError, match="cannot read photo.*c.jpg"):
        list_photos(tmp_path)
    (tmp_path / "c.jpg").unlink()
    Image.new("RGB", (40, 30)).save(tmp_path / "c.jpg")
    photos = list_photos(tmp_path)
    assert [p.name for p in photos] == ["a.jpg", "b.png", "c.jpg"] and photos[2].width == 40
    assert choose_camera_mode(photos, "auto") == "per-image"  # two sizes
    assert choose_camera_mode(photos[:2], "auto") == "single"
    with pytest.raises(ConfigError, match="one size"):
        choose_camera_mode(photos, "single")


def test_exif_focal_from_35mm_equivalent_and_absent(tmp_path):
    write_jpeg_with_focal_path = tmp_path / "f.jpg"
    Image.new("RGB", (600, 400)).save(tmp_path / "src.png")
    write_jpeg_with_focal(tmp_path / "src.png", write_jpeg_with_focal_path, 700.0)
    with Image.open(write_jpeg_with_focal_path) as im:
        f35 = round(700.0 / np.hypot(600, 400) * FULL_FRAME_DIAGONAL_MM)
        assert exif_focal_px(im) == pytest.approx(f35 / FULL_FRAME_DIAGONAL_MM * np.hypot(600, 400))
    with Image.open(tmp_path / "src.png") as im:
        assert exif_focal_px(im) is None


def test_umeyama_recovers_a_known_similarity_and_pose_errors_vanish():
    rng = np.random.default_rng(1)
    R = _rotation(np.array([0.3, -1.0, 0.5]), 0.7)
    cams = []
    for _ in range(6):
        Rc = _rotation(rng.normal(size=3), rng.uniform(0.1, 1.0))
        cam = np.eye(4)
        cam[:3, :3], cam[:3, 3] = Rc, rng.normal(size=3)
        cams.append(cam)
    ref = np.stack(cams)
    # the same cameras in a frame x_src = (R^T (x_ref - t)) / s: world -> camera = ref composed with that map
    s, t = 2.5, np.array([1.0, -2.0, 0.5])
    ref_from_src = np.eye(4)
    ref_from_src[:3, :3], ref_from_src[:3, 3] = s * R, t
    src = ref @ ref_from_src
    src[:, :3, :] /= np.linalg.norm(src[:, 0, :3], axis=1)[:, None, None]  # remove the scale from the rotation
    src[:, :3, 3] = -np.einsum("vij,vj->vi", src[:, :3, :3], (camera_centres(ref) - t) @ R / s)
    sim = umeyama(camera_centres(src), camera_centres(ref))
    np.testing.assert_allclose(sim.rotation, R, atol=1e-9)
    assert sim.scale == pytest.approx(s)
    errors = pose_errors(src, ref)
    assert errors.rotation_deg.max() < 1e-6 and errors.centre_relative.max() < 1e-9
    # a rotation perturbation of one view shows up as that view's error, in degrees
    bad = src.copy()
    centre = camera_centres(src)[2]
    bad[2, :3, :3] = _rotation(np.array([0.0, 0.0, 1.0]), np.radians(0.5)) @ bad[2, :3, :3]
    bad[2, :3, 3] = -bad[2, :3, :3] @ centre  # same centre, so the alignment is unchanged
    assert pose_errors(bad, ref).rotation_deg[2] == pytest.approx(0.5, abs=1e-6)
    with pytest.raises(CameraError, match="collinear"):
        umeyama(np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]), np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]))


def _result(parts: list[list[str]], photos: list[PhotoStatus]) -> SfmResult:
    return SfmResult(photo_dir=Path("."), photos=photos, parts=parts, camera_mode="single", exif_focal=[])


def test_diagnosis_warns_about_unregistered_and_split_and_fails_under_three():
    photos = [PhotoStatus(f"p{k}.jpg", 500, 3, 0) for k in range(4)]
    photos += [
        PhotoStatus("dark.jpg", 0, 0, None),
        PhotoStatus("other.jpg", 400, 0, None),
        PhotoStatus("weak.jpg", 400, 1, None),
        PhotoStatus("q0.jpg", 300, 2, 1),
        PhotoStatus("q1.jpg", 300, 2, 1),
    ]
    result = _result([[f"p{k}.jpg" for k in range(4)], ["q0.jpg", "q1.jpg"]], photos)
    split, missing = diagnose(result, SfmOptions())
    assert "split into 2 separate models" in split and "q0.jpg, q1.jpg" in split
    assert "3 of 9 photos did not register" in missing
    assert "dark.jpg: no features" in missing and "other.jpg: 400 features but no verified match" in missing
    assert "weak.jpg: matched 1 other photo(s)" in missing
    few = _result(
        [["p0.jpg", "p1.jpg"]],
        [PhotoStatus("p0.jpg", 9, 1, 0), PhotoStatus("p1.jpg", 9, 1, 0), PhotoStatus("x.jpg", 9, 0, None)],
    )
    with pytest.raises(SfmError, match="largest model holds only 2 .*x.jpg: 9 features"):
        diagnose(few, SfmOptions())
