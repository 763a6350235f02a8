"""``nr2 import 7scenes``: RGB-D frames (colour, millimetre depth PNG, camera-to-world pose) to a scene with GT."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from mvs.errors import SceneError
from mvs.importers.scene_writer import ImportOptions
from mvs.importers.sevenscenes import import_7scenes, read_depth_png
from mvs.io.pfm import read_pfm
from mvs.scene import load_scene
from mvs.synth import generate_sample


def _write_frames(root, views: int = 5):
    """A generated indoor scene written the way 7-Scenes stores its frames (numbered 0, 10, 20, ...)."""
    sample = generate_sample(4, "indoor", views=views, size=(64, 48))
    root.mkdir()
    np.savetxt(root / "camera-intrinsics.txt", sample.cameras[0].K)
    for i, (image, cam, depth) in enumerate(zip(sample.images, sample.cameras, sample.gt_depths, strict=True)):
        stem = root / f"frame-{10 * i:06d}"
        Image.fromarray(image).save(f"{stem}.color.png")
        Image.fromarray(np.round(depth * 1000).astype(np.uint16)).save(f"{stem}.depth.png")
        np.savetxt(f"{stem}.pose.txt", np.linalg.inv(cam.cam_T_world))
    return sample


def test_7scenes_frames_import_with_their_cameras_and_depth(tmp_path) -> None:
    sample = _write_frames(tmp_path / "src")
    summary = import_7scenes(tmp_path / "src", tmp_path / "scene", ImportOptions(num_src=3), start=10, gt_every=2)
    scene = load_scene(tmp_path / "scene")
    assert [v.name for v in summary.views] == [f"frame-{10 * i:06d}.color.png" for i in range(1, 5)]
    for view in summary.views:
        cam, src_cam = scene.camera(view.id), sample.cameras[view.id + 1]
        np.testing.assert_allclose(cam.cam_T_world, src_cam.cam_T_world, atol=1e-6)
        np.testing.assert_allclose(cam.K, src_cam.K, atol=1e-6)
        depth = sample.gt_depths[view.id + 1]
        measured = depth[depth > 0]
        # the range holds (nearly) all measured depth of the view
        assert np.mean((measured >= cam.depth_min) & (measured <= cam.depth_max)) > 0.97
    gt_files = sorted(p.name for p in (tmp_path / "scene" / "gt_depths").iterdir())
    assert gt_files == ["00000000.pfm", "00000002.pfm"]  # every 2nd imported view
    gt = read_pfm(tmp_path / "scene" / "gt_depths" / "00000002.pfm")
    np.testing.assert_allclose(gt, np.round(sample.gt_depths[3] * 1000) / 1000, atol=1e-6)
    assert all(summary.pairs[v] for v in summary.pairs)


def test_7scenes_importer_names_what_is_missing(tmp_path) -> None:
    _write_frames(tmp_path / "src", views=3)
    (tmp_path / "src" / "frame-000010.pose.txt").unlink()
    with pytest.raises(SceneError, match="frame-000010.pose.txt is missing"):
        import_7scenes(tmp_path / "src", tmp_path / "scene")
    with pytest.raises(SceneError, match="no frame-NNNNNN"):
        import_7scenes(tmp_path / "src", tmp_path / "scene", start=500)
    (tmp_path / "src" / "camera-intrinsics.txt").write_text("1 0 0\n0 1 0\n")
    with pytest.raises(SceneError, match="3x3"):
        import_7scenes(tmp_path / "src", tmp_path / "scene2", stop=10)


def test_depth_png_zero_and_saturated_values_are_unknown(tmp_path) -> None:
    raw = np.array([[0, 1500], [65535, 800]], dtype=np.uint16)
    Image.fromarray(raw).save(tmp_path / "d.png")
    np.testing.assert_allclose(read_depth_png(tmp_path / "d.png"), [[0, 1.5], [0, 0.8]])
