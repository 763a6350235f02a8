"""load_scene: a valid scene loads; each kind of unusable scene is refused, naming file and line."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scene_factory import write_scene

import mvs.scene
from mvs.errors import CameraError, ConfigError, SceneError
from mvs.io.cams import Camera, format_cam
from mvs.scene import Scene, SceneView, load_scene

# Line numbers in a file written by format_cam: 1 "extrinsic", 2-5 rows, 7 "intrinsic", 8-10 rows, 12 depth.
EXTRINSIC_LINE, INTRINSIC_LINE, DEPTH_LINE = 1, 7, 12
# Line numbers in a ring pair file of 4 views: 1 count, then per view i: 2 + 2i id, 3 + 2i sources.


def _src_line(view_index: int) -> int:
    return 3 + 2 * view_index


def _refusal(root: Path, error: type[Exception] = SceneError, **kwargs) -> str:
    """The message of the error load_scene raises; its type must be exactly ``error``."""
    with pytest.raises(error) as info:
        load_scene(root, **kwargs)
    assert type(info.value) is error, f"expected {error.__name__}, got {type(info.value).__name__}: {info.value}"
    return str(info.value)


def _first_line(message: str) -> str:
    return message.splitlines()[0]


# ---------------------------------------------------------------- a valid scene


def test_valid_scene_loads_with_views_sorted_and_everything_recorded(tmp_path: Path) -> None:
    written = write_scene(
        tmp_path / "s",
        num_views=5,
        first_id=3,
        sizes={5: (40, 30)},
        formats={4: "jpg"},
        with_gt=True,
    )
    scene = load_scene(written.root)
    assert isinstance(scene, Scene)
    assert scene.view_ids == [3, 4, 5, 6, 7]
    assert list(scene.views) == [3, 4, 5, 6, 7]
    assert len(scene) == 5
    assert scene.gt_depth_dir == written.root / "gt_depths"
    assert scene.gt_points_path == written.root / "gt_points.ply"
    assert scene.gt_depth_path(5) == written.root / "gt_depths" / "00000005.pfm"
    assert scene.gt_depth_path(99) is None
    for view_id, view in scene.views.items():
        assert view.id == view_id
        assert view.image_path == written.image_paths[view_id]
        cam = written.cameras[view_id]
        np.testing.assert_allclose(view.camera.K, cam.K, rtol=1e-9)
        np.testing.assert_allclose(view.camera.cam_T_world, cam.cam_T_world, rtol=1e-9, atol=1e-12)
        assert view.camera.depth_min == pytest.approx(cam.depth_min)
        assert view.camera.depth_max == pytest.approx(cam.depth_max)
        assert view.sources == written.pairs[view_id]
        assert view.source_ids == [s for s, _ in written.pairs[view_id]]
    assert scene.views[5].image_size == (40, 30)  # sizes may differ across views
    assert scene.views[3].image_size == (32, 24)
    assert scene.views[4].image_path.suffix == ".jpg"


def test_scene_without_ground_truth_records_none(tmp_path: Path) -> None:
    scene = load_scene(write_scene(tmp_path / "s").root)
    assert scene.gt_depth_dir is None and scene.gt_points_path is None
    assert scene.gt_depth_path(0) is None


def test_each_image_is_decoded_exactly_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    written = write_scene(tmp_path / "s", num_views=4)
    decoded: list[Path] = []
    real_read_image = mvs.scene.read_image

    def counting_read_image(path):
        decoded.append(Path(path))
        return real_read_image(path)

    monkeypatch.setattr(mvs.scene, "read_image", counting_read_image)
    load_scene(written.root)
    assert sorted(decoded) == sorted(written.image_paths.values())


def test_views_subset_restricts_sources_to_the_subset(tmp_path: Path) -> None:
    written = write_scene(tmp_path / "s", num_views=6, num_src=3)
    scene = load_scene(written.root, views=[0, 1, 2, 2])
    assert scene.view_ids == [0, 1, 2]
    for view in scene.views.values():
        assert view.source_ids, view
        assert set(view.source_ids) <= {0, 1, 2}
        kept = [(s, score) for s, score in written.pairs[view.id] if s in {0, 1, 2}]
        assert view.sources == kept


def test_max_views_keeps_the_first_views(tmp_path: Path) -> None:
    written = write_scene(tmp_path / "s", num_views=5, num_src=4)
    scene = load_scene(written.root, max_views=3)
    assert scene.view_ids == [0, 1, 2]
    assert set(scene.views[0].source_ids) == {1, 2}
    assert load_scene(written.root, views=[1, 3, 4], max_views=2).view_ids == [1, 3]


def test_max_views_below_one_is_a_config_error(tmp_path: Path) -> None:
    written = write_scene(tmp_path / "s")
    with pytest.raises(ConfigError, match="max_views"):
        load_scene(written.root, max_views=0)
    with pytest.raises(ConfigError, match="max_views"):
        load_scene(tmp_path / "not-even-a-scene", max_views=0)  # arguments are checked first


def test_non_integer_view_ids_are_a_config_error(tmp_path: Path) -> None:
    written = write_scene(tmp_path / "s")
    with pytest.raises(ConfigError, match=r"\['two'\]"):
        load_scene(written.root, views=[1, "two"])
    assert load_scene(written.root, views=np.array([1, 2])).view_ids == [1, 2]


def test_only_selected_views_are_decoded(tmp_path: Path) -> None:
    written = write_scene(tmp_path / "s", num_views=4, num_src=3)
    written.image_paths[3].write_bytes(b"broken")
    assert load_scene(written.root, views=[0, 1]).view_ids == [0, 1]
    assert str(written.image_paths[3]) in _refusal(written.root)


def test_hand_built_scene_is_sorted_and_checked(tmp_path: Path) -> None:
    written = write_scene(tmp_path / "s")
    cam = written.cameras[0]
    views = {2: SceneView(2, tmp_path / "b.png", cam, [(1, 1.0)]), 1: SceneView(1, tmp_path / "a.png", cam, [])}
    assert list(Scene(tmp_path, views).views) == [1, 2]
    with pytest.raises(SceneError, match="id 5"):
        Scene(tmp_path, {1: SceneView(5, tmp_path / "a.png", cam, [])})
    with pytest.raises(SceneError, match="view 7 is not in the scene"):
        Scene(tmp_path, views).view(7)


# ---------------------------------------------------------------- layout


def test_missing_root_is_refused(tmp_path: Path) -> None:
    root = tmp_path / "nowhere"
    message = _refusal(root)
    assert _first_line(message).startswith(f"{root}:")
    assert "does not exist" in message


def test_root_that_is_a_file_is_refused(tmp_path: Path) -> None:
    root = tmp_path / "scene.zip"
    root.write_bytes(b"PK")
    assert "not a folder" in _refusal(root)


@pytest.mark.parametrize("part", ["images", "cams", "pair.txt"])
def test_missing_part_is_refused(tmp_path: Path, part: str) -> None:
    written = write_scene(tmp_path / "s", skip=[part])
    message = _refusal(written.root)
    assert _first_line(message).startswith(f"{written.root / part}:")
    assert "missing" in _first_line(message)


def test_all_missing_parts_are_listed(tmp_path: Path) -> None:
    root = tmp_path / "empty"
    root.mkdir()
    message = _refusal(root)
    for part in ("images", "cams", "pair.txt"):
        assert str(root / part) in message


# ---------------------------------------------------------------- file names


def test_image_without_camera_is_refused(tmp_path: Path) -> None:
    written = write_scene(tmp_path / "s", skip_cams=[2])
    message = _refusal(written.root)
    assert _first_line(message).startswith(f"{written.image_paths[2]}:")
    assert str(written.cam_path(2)) in _first_line(message)


def test_camera_without_image_is_refused(tmp_path: Path) -> None:
    written = write_scene(tmp_path / "s", skip_images=[2])
    message = _refusal(written.root)
    assert _first_line(message).startswith(f"{written.cam_path(2)}:")
    assert "has no image" in _first_line(message)
    # The pair file still names view 2: reported too, with its line.
    assert f"{written.pair_path}:{2 + 2 * 2}: reference view 2 has no image" in message


@pytest.mark.parametrize(
    "stray",
    ["images/notes.txt", "cams/notes.txt", "images/0001.png", "cams/00000001.txt", "images/00000001.png.bak"],
)
def test_unexpected_file_is_refused(tmp_path: Path, stray: str) -> None:
    written = write_scene(tmp_path / "s", extra_files={stray: b"x"})
    message = _refusal(written.root)
    folder = (written.root / stray).parent
    assert _first_line(message).startswith(f"{folder}:")
    assert str(written.root / stray) in _first_line(message)


def test_all_unexpected_files_are_listed(tmp_path: Path) -> None:
    strays = ["images/notes.txt", "images/IMG_0001.JPG", "images/sub/00000000.png"]
    written = write_scene(tmp_path / "s", extra_files={s: b"x" for s in strays})
    first = _first_line(_refusal(written.root))
    assert "3 unexpected entries" in first
    for name in ("notes.txt", "IMG_0001.JPG", "sub"):
        assert str(written.root / "images" / name) in first


def test_two_images_for_one_view_are_refused(tmp_path: Path) -> None:
    written = write_scene(tmp_path / "s")
    jpg = written.root / "images" / "00000001.jpg"
    Image.fromarray(written.images[1]).save(jpg, format="JPEG")
    message = _refusal(written.root)
    assert _first_line(message).startswith(f"{written.root / 'images'}:")
    assert "view 1 has 2 images" in message
    assert str(jpg) in message and str(written.image_paths[1]) in message


# ---------------------------------------------------------------- images


def test_unreadable_image_is_refused(tmp_path: Path) -> None:
    written = write_scene(tmp_path / "s")
    written.image_paths[1].write_bytes(b"this is not a png")
    message = _refusal(written.root)
    assert _first_line(message).startswith(f"{written.image_paths[1]}:")
    assert "cannot decode" in message


@pytest.mark.parametrize("image_format", ["png", "jpg"])
def test_truncated_image_is_refused(tmp_path: Path, image_format: str) -> None:
    written = write_scene(tmp_path / "s", image_format=image_format)
    path = written.image_paths[2]
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    message = _refusal(written.root)
    assert _first_line(message).startswith(f"{path}:")
    assert "truncated" in message


# ---------------------------------------------------------------- cameras


def _cam_text_of(cam: Camera, **changes) -> str:
    return format_cam(replace(cam, **changes))


def _matrix(base: np.ndarray, index: tuple[int, int], value: float) -> np.ndarray:
    out = base.copy()
    out[index] = value
    return out


CAMERA_CASES = {
    # name: (change to the camera or its text, expected line, expected words)
    "nan_in_K": (lambda c: {"K": _matrix(c.K, (0, 0), np.nan)}, INTRINSIC_LINE, "non-finite"),
    "inf_in_K": (lambda c: {"K": _matrix(c.K, (1, 2), np.inf)}, INTRINSIC_LINE, "non-finite"),
    "singular_K": (lambda c: {"K": _matrix(_matrix(c.K, (0, 0), 0.0), (0, 2), 0.0)}, INTRINSIC_LINE, "singular"),
    "negative_focal": (lambda c: {"K": _matrix(c.K, (1, 1), -c.K[1, 1])}, INTRINSIC_LINE, "focal"),
    "scaled_rotation": (
        lambda c: {"cam_T_world": np.diag([1.1, 1.1, 1.1, 1.0]) @ c.cam_T_world},
        EXTRINSIC_LINE,
        "not orthonormal",
    ),
    "reflection": (
        lambda c: {"cam_T_world": np.diag([1.0, 1.0, -1.0, 1.0]) @ c.cam_T_world},
        EXTRINSIC_LINE,
        "not orthonormal",
    ),
    "nan_in_extrinsic": (
        lambda c: {"cam_T_world": _matrix(c.cam_T_world, (0, 3), np.nan)},
        EXTRINSIC_LINE,
        "non-finite",
    ),
    "depth_min_negative": (lambda c: {"depth_min": -1.0}, DEPTH_LINE, "depth_min must be > 0"),
    "depth_min_zero": (lambda c: {"depth_min": 0.0}, DEPTH_LINE, "depth_min must be > 0"),
    "depth_min_above_max": (lambda c: {"depth_min": 5.0, "depth_max": 4.0}, DEPTH_LINE, "must be < depth_max"),
    "depth_min_equals_max": (lambda c: {"depth_min": 4.0, "depth_max": 4.0}, DEPTH_LINE, "must be < depth_max"),
}


@pytest.mark.parametrize("case", sorted(CAMERA_CASES))
def test_impossible_camera_is_refused(tmp_path: Path, case: str) -> None:
    change, line, words = CAMERA_CASES[case]
    base = write_scene(tmp_path / "base").cameras[1]
    written = write_scene(tmp_path / "s", cam_texts={1: _cam_text_of(base, **change(base))})
    message = _refusal(written.root, CameraError)
    assert _first_line(message).startswith(f"{written.cam_path(1)}:{line}:")
    assert words in _first_line(message)


CAMERA_TEXT_CASES = {
    # name: (text edit (line number -> new text), expected line, expected words)
    "bad_number": ({9: "0 abc 12"}, 9, "cannot parse"),
    "short_row": ({3: "0 1 0"}, 3, "needs 4 numbers"),
    "two_depth_values_negative_interval": ({12: "3 -0.01"}, 12, "must be < depth_max"),
    "num_depth_not_integer": ({12: "1.5 0.01 2.5"}, 12, "NUM_DEPTH"),
    "num_depth_infinite": ({12: "1.5 0.01 inf"}, 12, "NUM_DEPTH"),
    "five_depth_values": ({12: "1 2 3 4 5"}, 12, "2, 3 or 4 values"),
}


@pytest.mark.parametrize("case", sorted(CAMERA_TEXT_CASES))
def test_malformed_camera_file_is_refused(tmp_path: Path, case: str) -> None:
    edits, line, words = CAMERA_TEXT_CASES[case]
    base = write_scene(tmp_path / "base").cameras[1]
    rows = format_cam(base).splitlines()
    for number, text in edits.items():
        rows[number - 1] = text
    written = write_scene(tmp_path / "s", cam_texts={1: "\n".join(rows) + "\n"})
    message = _refusal(written.root, CameraError)
    assert _first_line(message).startswith(f"{written.cam_path(1)}:{line}:")
    assert words in _first_line(message)


def test_principal_point_outside_the_image_is_refused(tmp_path: Path) -> None:
    base = write_scene(tmp_path / "base").cameras[1]
    four_times = base.scaled(4.0, 4.0)  # a camera for 128x96 images given with 32x24 images
    written = write_scene(tmp_path / "s", cameras={1: four_times})
    message = _refusal(written.root, CameraError)
    assert _first_line(message).startswith(f"{written.cam_path(1)}:")
    assert "principal point" in message and "32x24" in message


def test_camera_and_image_problems_together_are_a_scene_error(tmp_path: Path) -> None:
    base = write_scene(tmp_path / "base").cameras[0]
    written = write_scene(tmp_path / "s", cam_texts={0: _cam_text_of(base, depth_min=-1.0)})
    written.image_paths[2].write_bytes(b"junk")
    message = _refusal(written.root, SceneError)
    assert _first_line(message).startswith(f"{written.cam_path(0)}:{DEPTH_LINE}:")
    assert str(written.image_paths[2]) in message
    assert "1 more problem" in message


# ---------------------------------------------------------------- pair file


def _ring_pairs() -> dict[int, list[tuple[int, float]]]:
    return {0: [(1, 5.0), (3, 5.0)], 1: [(0, 5.0), (2, 5.0)], 2: [(1, 5.0), (3, 5.0)], 3: [(0, 5.0), (2, 5.0)]}


def test_pair_source_out_of_range_is_refused(tmp_path: Path) -> None:
    pairs = _ring_pairs()
    pairs[1] = [(0, 5.0), (7, 2.0)]
    written = write_scene(tmp_path / "s", pairs=pairs)
    first = _first_line(_refusal(written.root))
    assert first.startswith(f"{written.pair_path}:{_src_line(1)}:")
    assert "7" in first and "not views of the scene" in first


def test_pair_self_reference_is_refused(tmp_path: Path) -> None:
    pairs = _ring_pairs()
    pairs[2] = [(2, 5.0), (1, 5.0)]
    written = write_scene(tmp_path / "s", pairs=pairs)
    first = _first_line(_refusal(written.root))
    assert first.startswith(f"{written.pair_path}:{_src_line(2)}:")
    assert "lists itself" in first


def test_pair_duplicate_source_is_refused(tmp_path: Path) -> None:
    pairs = _ring_pairs()
    pairs[3] = [(0, 5.0), (0, 4.0)]
    written = write_scene(tmp_path / "s", pairs=pairs)
    first = _first_line(_refusal(written.root))
    assert first.startswith(f"{written.pair_path}:{_src_line(3)}:")
    assert "twice" in first


def test_pair_reference_without_image_is_refused(tmp_path: Path) -> None:
    pairs = _ring_pairs()
    pairs[9] = [(0, 1.0)]
    written = write_scene(tmp_path / "s", pairs=pairs)
    first = _first_line(_refusal(written.root))
    ref_line = 2 + 2 * 4  # view 9 is the fifth entry
    assert first.startswith(f"{written.pair_path}:{ref_line}:")
    assert "reference view 9 has no image" in first


def test_pair_missing_a_view_is_refused(tmp_path: Path) -> None:
    pairs = _ring_pairs()
    del pairs[3]
    pairs[0] = [(1, 5.0)]
    pairs[2] = [(1, 5.0)]
    written = write_scene(tmp_path / "s", pairs=pairs)
    first = _first_line(_refusal(written.root))
    assert first.startswith(f"{written.pair_path}:")
    assert "view(s) 3 have images but no entry" in first


def test_malformed_pair_file_is_refused_with_its_line(tmp_path: Path) -> None:
    written = write_scene(tmp_path / "s", pair_text="2\n0\n1 1 x\n1\n1 0 1.0\n")
    first = _first_line(_refusal(written.root))
    assert first.startswith(f"{written.pair_path}:3:")
    assert "score must be a number" in first


# ---------------------------------------------------------------- selection


def test_single_view_scene_is_refused(tmp_path: Path) -> None:
    written = write_scene(tmp_path / "s", num_views=1, pairs={0: []})
    first = _first_line(_refusal(written.root))
    assert first.startswith(f"{written.root}:")
    assert "1 view(s)" in first and "at least 2" in first


def test_subset_of_one_view_is_refused(tmp_path: Path) -> None:
    written = write_scene(tmp_path / "s")
    first = _first_line(_refusal(written.root, views=[1]))
    assert first.startswith(f"{written.root}:")
    assert "selection keeps 1 view(s)" in first


def test_max_views_of_one_is_refused(tmp_path: Path) -> None:
    written = write_scene(tmp_path / "s")
    assert "selection keeps 1 view(s)" in _refusal(written.root, max_views=1)


def test_subset_with_unknown_ids_is_refused(tmp_path: Path) -> None:
    written = write_scene(tmp_path / "s")
    first = _first_line(_refusal(written.root, views=[0, 1, 42, 17]))
    assert first.startswith(f"{written.root}:")
    assert "requested view(s) 17, 42 are not in the scene" in first


def test_subset_reference_without_source_is_refused(tmp_path: Path) -> None:
    written = write_scene(tmp_path / "s", num_views=6, num_src=1)
    # View 0's only source is 1, view 3's is 2: neither is selected.
    message = _refusal(written.root, views=[0, 3])
    assert _first_line(message).startswith(f"{written.pair_path}:{_src_line(0)}: view 0")
    assert f"{written.pair_path}:{_src_line(3)}: view 3" in message


def test_reference_with_no_sources_is_refused(tmp_path: Path) -> None:
    pairs = _ring_pairs()
    pairs[2] = []
    written = write_scene(tmp_path / "s", pairs=pairs)
    first = _first_line(_refusal(written.root))
    assert first.startswith(f"{written.pair_path}:{_src_line(2)}: view 2 lists no source views")


# ---------------------------------------------------------------- several problems


def test_several_problems_are_listed_first_one_precise(tmp_path: Path) -> None:
    pairs = _ring_pairs()
    pairs[1] = [(0, 5.0), (8, 1.0)]
    written = write_scene(tmp_path / "s", pairs=pairs, skip_cams=[3], extra_files={"cams/readme.md": b"x"})
    message = _refusal(written.root)
    lines = message.splitlines()
    assert lines[0].startswith(f"{written.root / 'cams'}:")
    assert "readme.md" in lines[0]
    assert "2 more problem(s)" in lines[1]
    assert f"{written.image_paths[3]}: image has no camera file" in message
    assert f"{written.pair_path}:{_src_line(1)}:" in message
