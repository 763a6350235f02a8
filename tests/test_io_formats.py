"""MVSNet file formats: PFM, camera files, pair files and images, against hand-made files."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from PIL import Image, ImageFile

from mvs.errors import CameraError, SceneError, ShapeError
from mvs.io.cams import DEFAULT_NUM_DEPTH, Camera, format_cam, read_cam, write_cam
from mvs.io.images import image_size, read_image, write_png
from mvs.io.pair import format_pair, read_pair, read_pair_with_lines, write_pair
from mvs.io.pfm import PFMError, read_pfm, write_pfm

# ---------------------------------------------------------------- PFM


def _floats_le(values: list[float]) -> bytes:
    return struct.pack(f"<{len(values)}f", *values)


def _floats_be(values: list[float]) -> bytes:
    return struct.pack(f">{len(values)}f", *values)


def test_pfm_one_channel_hand_made_file_is_read_bottom_to_top(tmp_path: Path) -> None:
    # 3 wide, 2 high. Stored rows bottom first: [4 5 6] then [1 2 3].
    path = tmp_path / "d.pfm"
    path.write_bytes(b"Pf\n3 2\n-1.0\n" + _floats_le([4, 5, 6, 1, 2, 3]))
    depth = read_pfm(path)
    assert depth.dtype == np.float32
    np.testing.assert_array_equal(depth, [[1, 2, 3], [4, 5, 6]])


def test_pfm_big_endian_hand_made_file(tmp_path: Path) -> None:
    path = tmp_path / "d.pfm"
    path.write_bytes(b"Pf\n2 2\n1.0\n" + _floats_be([3.5, 4.5, 1.5, 2.5]))
    np.testing.assert_array_equal(read_pfm(path), [[1.5, 2.5], [3.5, 4.5]])


def test_pfm_width_and_height_on_separate_lines(tmp_path: Path) -> None:
    path = tmp_path / "d.pfm"
    path.write_bytes(b"Pf\n2\n1\n-1\n" + _floats_le([7, 8]))
    np.testing.assert_array_equal(read_pfm(path), [[7, 8]])


def test_pfm_three_channel_hand_made_file(tmp_path: Path) -> None:
    # 1 wide, 2 high, RGB interleaved per pixel; bottom pixel first.
    path = tmp_path / "c.pfm"
    path.write_bytes(b"PF\n1 2\n-1\n" + _floats_le([7, 8, 9, 1, 2, 3]))
    colour = read_pfm(path)
    assert colour.shape == (2, 1, 3)
    np.testing.assert_array_equal(colour[:, 0], [[1, 2, 3], [7, 8, 9]])


def test_write_pfm_produces_the_hand_made_bytes(tmp_path: Path) -> None:
    path = tmp_path / "d.pfm"
    write_pfm(path, np.array([[1, 2, 3], [4, 5, 6]], np.float32))
    assert path.read_bytes() == b"Pf\n3 2\n-1\n" + _floats_le([4, 5, 6, 1, 2, 3])
    write_pfm(path, np.array([[[1, 2, 3]], [[7, 8, 9]]], np.float32))
    assert path.read_bytes() == b"PF\n1 2\n-1\n" + _floats_le([7, 8, 9, 1, 2, 3])
    assert not list(tmp_path.glob("*.tmp"))


@pytest.mark.parametrize("shape", [(5, 7), (4, 6, 3)])
def test_pfm_round_trip(tmp_path: Path, shape: tuple[int, ...]) -> None:
    rng = np.random.default_rng(0)
    image = rng.normal(size=shape).astype(np.float32)
    image.flat[0] = np.nan
    image.flat[1] = np.inf
    write_pfm(tmp_path / "x.pfm", image)
    back = read_pfm(tmp_path / "x.pfm")
    assert back.shape == shape and back.dtype == np.float32
    np.testing.assert_array_equal(back, image)


@pytest.mark.parametrize(
    ("content", "words"),
    [
        (b"P6\n2 2\n255\n", "not a PFM file"),
        (b"Pf\n2 2\n-1\n" + _floats_le([1, 2, 3]), "truncated PFM data"),
        (b"Pf\n2 2\n-1\n" + b"\x00" * 13, "truncated PFM data"),
        (b"Pf\n2 x\n-1\n", "malformed PFM header"),
        (b"Pf\n2 2 2\n-1\n", "malformed PFM header"),
        (b"Pf\n0 2\n-1\n", "invalid PFM size"),
        (b"Pf\n2 2\n", "truncated PFM header"),
    ],
)
def test_malformed_pfm_is_refused(tmp_path: Path, content: bytes, words: str) -> None:
    path = tmp_path / "bad.pfm"
    path.write_bytes(content)
    with pytest.raises(PFMError) as info:
        read_pfm(path)
    assert str(info.value).startswith(f"{path}:")
    assert words in str(info.value)


def test_missing_pfm_is_refused(tmp_path: Path) -> None:
    with pytest.raises(PFMError, match="cannot open"):
        read_pfm(tmp_path / "none.pfm")


def test_write_pfm_refuses_other_shapes(tmp_path: Path) -> None:
    with pytest.raises(PFMError, match=r"\(2, 2, 2\)"):
        write_pfm(tmp_path / "x.pfm", np.zeros((2, 2, 2)))


# ---------------------------------------------------------------- camera files

CAM_HEAD = """extrinsic
0 -1 0 0.5
1 0 0 -0.25
0 0 1 2
0 0 0 1

intrinsic
100 0 15.5
0 110 11.5
0 0 1

"""


@pytest.mark.parametrize(
    ("depth_line", "depth_min", "depth_max"),
    [
        ("2.0 0.01", 2.0, 2.0 + (DEFAULT_NUM_DEPTH - 1) * 0.01),
        ("2.0 0.01 256", 2.0, 2.0 + 255 * 0.01),
        ("2.0 0.01 256 5.5", 2.0, 5.5),
    ],
)
def test_camera_file_with_2_3_or_4_depth_values(
    tmp_path: Path, depth_line: str, depth_min: float, depth_max: float
) -> None:
    path = tmp_path / "00000000_cam.txt"
    path.write_text(CAM_HEAD + depth_line + "\n")
    cam = read_cam(path)
    np.testing.assert_array_equal(cam.K, [[100, 0, 15.5], [0, 110, 11.5], [0, 0, 1]])
    np.testing.assert_array_equal(cam.cam_T_world[:3, 3], [0.5, -0.25, 2])
    np.testing.assert_array_equal(cam.cam_T_world[0, :3], [0, -1, 0])
    assert cam.depth_min == depth_min
    assert cam.depth_max == pytest.approx(depth_max, rel=1e-12)
    np.testing.assert_allclose(cam.center, [0.25, 0.5, -2.0])  # -R^T t


def test_camera_file_round_trip(tmp_path: Path) -> None:
    angle = 0.3
    rot = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    cam_T_world = np.eye(4)
    cam_T_world[:3, :3] = rot
    cam_T_world[:3, 3] = [0.1, -0.2, 3.3]
    cam = Camera(K=np.array([[523.25, 0, 319.5], [0, 521.5, 239.5], [0, 0, 1.0]]), cam_T_world=cam_T_world,
                 depth_min=0.425, depth_max=9.75)  # fmt: skip
    path = tmp_path / "00000007_cam.txt"
    write_cam(path, cam, num_depth=128)
    back = read_cam(path)
    np.testing.assert_allclose(back.K, cam.K, rtol=1e-9)
    np.testing.assert_allclose(back.cam_T_world, cam.cam_T_world, rtol=1e-9, atol=1e-12)
    assert back.depth_min == pytest.approx(cam.depth_min, rel=1e-9)
    assert back.depth_max == pytest.approx(cam.depth_max, rel=1e-9)
    depth_line = format_cam(cam, num_depth=128).splitlines()[11].split()
    assert int(depth_line[2]) == 128
    assert float(depth_line[1]) == pytest.approx((9.75 - 0.425) / 127)


@pytest.mark.parametrize(
    ("text", "line", "words"),
    [
        (CAM_HEAD.replace("intrinsic", "intrinsics"), None, "missing 'intrinsic' section"),
        (CAM_HEAD.replace("0 110 11.5", "0 110"), 9, "needs 3 numbers"),
        (CAM_HEAD.replace("1 0 0 -0.25", "1 0 0 minus"), 3, "cannot parse"),
        (CAM_HEAD.replace("100 0 15.5", "0 0 15.5"), 7, "singular"),
        (CAM_HEAD.replace("0 -1 0 0.5", "0 -2 0 0.5"), 1, "not orthonormal"),
        (CAM_HEAD + "2 0.01 256 1.0\n", 12, "must be < depth_max"),
        (CAM_HEAD + "0 0.01\n", 12, "depth_min must be > 0"),
        (CAM_HEAD + "2 0.01 nan\n", 12, "NUM_DEPTH"),
        (CAM_HEAD + "2\n", 12, "2, 3 or 4 values"),
        (CAM_HEAD, None, "missing depth line"),
    ],
)
def test_malformed_camera_file_names_file_and_line(tmp_path: Path, text: str, line: int | None, words: str) -> None:
    path = tmp_path / "00000003_cam.txt"
    path.write_text(text)
    with pytest.raises(CameraError) as info:
        read_cam(path)
    message = str(info.value)
    assert message.startswith(f"{path}:{line}:" if line is not None else f"{path}:")
    assert words in message


def test_unreadable_camera_file(tmp_path: Path) -> None:
    path = tmp_path / "00000003_cam.txt"
    path.write_bytes(b"\xff\xfe extrinsic")
    with pytest.raises(CameraError, match="cannot read camera file"):
        read_cam(path)


# ---------------------------------------------------------------- pair files

PAIR_TEXT = """3

0
2 1 120.5 2 33.25
1
1 0 101.0

2
2 0 10 1 9.5
"""


def test_pair_hand_made_file_with_blank_lines(tmp_path: Path) -> None:
    path = tmp_path / "pair.txt"
    path.write_text(PAIR_TEXT)
    pairs, lines = read_pair_with_lines(path)
    assert pairs == {0: [(1, 120.5), (2, 33.25)], 1: [(0, 101.0)], 2: [(0, 10.0), (1, 9.5)]}
    assert lines == {0: (3, 4), 1: (5, 6), 2: (8, 9)}
    assert read_pair(path) == pairs


def test_pair_round_trip_and_exact_text(tmp_path: Path) -> None:
    pairs = {4: [(5, 2.5), (6, 1.0)], 5: [(4, 2.5)], 6: []}
    path = tmp_path / "pair.txt"
    write_pair(path, pairs)
    assert path.read_text() == "3\n4\n2 5 2.5000 6 1.0000\n5\n1 4 2.5000\n6\n0\n"
    assert read_pair(path) == pairs
    assert format_pair(pairs) == path.read_text()


@pytest.mark.parametrize(
    ("text", "line", "words"),
    [
        ("", None, "empty pair file"),
        ("two\n", 1, "view count must be an integer"),
        ("2 views\n0\n1 1 1\n1\n1 0 1\n", 1, "number of views alone"),
        ("2\n0\n1 1 1\n", None, "5 non-empty lines are expected, got 3"),
        ("2\n0 1\n1 1 1\n1\n1 0 1\n", 2, "single reference id"),
        ("2\nx\n1 1 1\n1\n1 0 1\n", 2, "reference id must be an integer"),
        ("2\n0\n2 1 1\n1\n1 0 1\n", 3, "5 values are expected"),
        ("2\n0\n1 1 high\n1\n1 0 1\n", 3, "score must be a number"),
        ("2\n0\n1 0 1\n1\n1 0 1\n", 3, "lists itself"),
        ("2\n0\n2 1 1 1 2\n1\n1 0 1\n", 3, "twice"),
        ("2\n0\n1 1 1\n0\n1 1 1\n", 4, "appears twice (first on line 2)"),
        ("2\n0\n1 1.5 1\n1\n1 0 1\n", 3, "source id must be an integer"),
    ],
)
def test_malformed_pair_file_names_file_and_line(tmp_path: Path, text: str, line: int | None, words: str) -> None:
    path = tmp_path / "pair.txt"
    path.write_text(text)
    with pytest.raises(SceneError) as info:
        read_pair(path)
    message = str(info.value)
    assert message.startswith(f"{path}:{line}:" if line is not None else f"{path}:")
    assert words in message


def test_missing_pair_file(tmp_path: Path) -> None:
    with pytest.raises(SceneError, match="cannot read pair file"):
        read_pair(tmp_path / "pair.txt")


# ---------------------------------------------------------------- images


def _noise(height: int, width: int, channels: int, seed: int = 0) -> np.ndarray:
    shape = (height, width) if channels == 1 else (height, width, channels)
    return np.random.default_rng(seed).integers(0, 256, size=shape, dtype=np.uint8)


def test_read_rgb_png_exactly(tmp_path: Path) -> None:
    pixels = _noise(24, 32, 3)
    Image.fromarray(pixels).save(tmp_path / "a.png")
    image = read_image(tmp_path / "a.png")
    assert image.dtype == np.uint8 and image.shape == (24, 32, 3)
    np.testing.assert_array_equal(image, pixels)


def test_read_grey_png_repeats_the_channel(tmp_path: Path) -> None:
    grey = _noise(24, 32, 1)
    Image.fromarray(grey).save(tmp_path / "g.png")
    image = read_image(tmp_path / "g.png")
    assert image.shape == (24, 32, 3)
    for c in range(3):
        np.testing.assert_array_equal(image[:, :, c], grey)


def test_read_rgba_png_drops_alpha(tmp_path: Path) -> None:
    rgba = _noise(24, 32, 4)
    Image.fromarray(rgba).save(tmp_path / "a.png")
    np.testing.assert_array_equal(read_image(tmp_path / "a.png"), rgba[:, :, :3])


def test_read_palette_png_expands_colours(tmp_path: Path) -> None:
    index = np.tile(np.arange(4, dtype=np.uint8), (24, 8))
    palette_image = Image.fromarray(index, mode="P")
    palette = [0, 0, 0, 255, 0, 0, 0, 255, 0, 0, 0, 255]
    palette_image.putpalette(palette + [0] * (768 - len(palette)))
    palette_image.save(tmp_path / "p.png")
    image = read_image(tmp_path / "p.png")
    assert image.shape == (24, 32, 3)
    np.testing.assert_array_equal(image[0, :4], [[0, 0, 0], [255, 0, 0], [0, 255, 0], [0, 0, 255]])


def test_read_sixteen_bit_grey_png_rescales(tmp_path: Path) -> None:
    grey16 = np.array([[0, 257, 65535], [32896, 1000, 65280]], dtype=np.uint16)
    Image.fromarray(grey16).save(tmp_path / "g16.png")
    image = read_image(tmp_path / "g16.png")
    np.testing.assert_array_equal(image[:, :, 0], [[0, 1, 255], [128, 4, 254]])
    np.testing.assert_array_equal(image[:, :, 0], image[:, :, 2])


def test_read_jpeg(tmp_path: Path) -> None:
    pixels = np.full((24, 32, 3), (200, 100, 50), dtype=np.uint8)
    Image.fromarray(pixels).save(tmp_path / "a.jpg", quality=95)
    image = read_image(tmp_path / "a.jpg")
    assert image.shape == (24, 32, 3)
    assert np.abs(image.astype(int) - pixels).max() <= 3


@pytest.mark.parametrize("fmt", ["PNG", "JPEG"])
def test_truncated_image_is_refused_but_header_still_reads(tmp_path: Path, fmt: str) -> None:
    path = tmp_path / ("t.png" if fmt == "PNG" else "t.jpg")
    Image.fromarray(_noise(24, 32, 3)).save(path, format=fmt)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])
    assert image_size(path) == (32, 24)  # the header alone does not reveal truncation
    with pytest.raises(SceneError) as info:
        read_image(path)
    assert str(info.value).startswith(f"{path}:")
    assert "truncated" in str(info.value)


def test_truncation_cannot_be_hidden_by_pillow_flag(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "a.png"
    Image.fromarray(_noise(24, 32, 3)).save(path)
    monkeypatch.setattr(ImageFile, "LOAD_TRUNCATED_IMAGES", True)
    with pytest.raises(SceneError, match="LOAD_TRUNCATED_IMAGES"):
        read_image(path)


def test_not_an_image_or_missing_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "notes.png"
    path.write_text("hello")
    for read in (read_image, image_size):
        with pytest.raises(SceneError) as info:
            read(path)
        assert str(info.value).startswith(f"{path}:")
        with pytest.raises(SceneError, match="does not exist"):
            read(tmp_path / "missing.png")


def test_image_size_is_width_then_height(tmp_path: Path) -> None:
    Image.fromarray(_noise(24, 32, 3)).save(tmp_path / "a.jpg")
    assert image_size(tmp_path / "a.jpg") == (32, 24)


@pytest.mark.parametrize("channels", [1, 3, 4])
def test_write_png_round_trip(tmp_path: Path, channels: int) -> None:
    pixels = _noise(24, 32, channels)
    path = tmp_path / "preview.png"
    write_png(path, pixels)
    with Image.open(path) as im:
        assert im.format == "PNG"
        np.testing.assert_array_equal(np.asarray(im), pixels)
    assert not list(tmp_path.glob("*.tmp"))


@pytest.mark.parametrize(
    ("array", "words"),
    [
        (np.zeros((4, 4, 2), np.uint8), "expected shape"),
        (np.zeros((4,), np.uint8), "rank"),
        (np.zeros((4, 4, 3), np.float32), "dtype uint8"),
        (np.zeros((0, 4, 3), np.uint8), "empty"),
    ],
)
def test_write_png_refuses_bad_arrays(tmp_path: Path, array: np.ndarray, words: str) -> None:
    with pytest.raises(ShapeError, match=words):
        write_png(tmp_path / "x.png", array)
    assert not (tmp_path / "x.png").exists()
