"""Resolution policy: processed_size and prepare_view (image resized, K scaled to match)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scene_factory import write_scene

from mvs.errors import ConfigError, SceneError
from mvs.io.cams import Camera
from mvs.io.images import write_png
from mvs.scene import DEFAULT_DIVISOR, load_scene, prepare_view, processed_size

# ---------------------------------------------------------------- processed_size


@pytest.mark.parametrize(
    ("size", "max_dim", "divisor", "expected"),
    [
        ((1600, 1200), 640, 8, (640, 480)),  # DTU
        ((1920, 1080), 640, 8, (640, 360)),  # Tanks and Temples
        ((1200, 1600), 640, 8, (480, 640)),  # portrait
        ((641, 480), 640, 8, (640, 472)),  # 480 * 640 / 641 = 479.25 -> 479 -> 472
        ((30, 20), 640, 8, (24, 16)),  # never upscale, only floor to multiples
        ((32, 24), 32, 8, (32, 24)),  # already fine: unchanged
        ((100, 100), None, 8, (96, 96)),  # no limit
        ((30, 22), 640, 4, (28, 20)),
        ((1000, 7), 1000, 1, (1000, 7)),
    ],
)
def test_processed_size_table(size, max_dim, divisor, expected) -> None:
    assert processed_size(*size, max_dim, divisor) == expected


def test_processed_size_default_divisor_is_8() -> None:
    assert DEFAULT_DIVISOR == 8
    assert processed_size(1001, 999, 2000) == (1000, 992)


def test_processed_size_properties_over_many_sizes() -> None:
    rng = np.random.default_rng(3)
    for _ in range(2000):
        width, height = (int(x) for x in rng.integers(8, 5000, size=2))
        divisor = int(rng.choice([1, 4, 8, 16, 32]))
        max_dim = int(rng.integers(max(divisor, 32), 4000))
        longest = max(width, height)
        scaled = [side * max_dim // longest if longest > max_dim else side for side in (width, height)]
        if min(scaled) < divisor:
            with pytest.raises(SceneError, match="too thin"):
                processed_size(width, height, max_dim, divisor)
            continue
        out_w, out_h = processed_size(width, height, max_dim, divisor)
        assert out_w % divisor == 0 and out_h % divisor == 0
        assert max(out_w, out_h) <= max_dim
        assert out_w <= width and out_h <= height, "never upscale"
        scale = min(1.0, max_dim / max(width, height))
        # the nearest lower multiple of the scaled size: less than one divisor below it
        assert width * scale - divisor - 1e-6 < out_w <= width * scale + 1e-6
        assert height * scale - divisor - 1e-6 < out_h <= height * scale + 1e-6


@pytest.mark.parametrize(
    ("args", "error", "words"),
    [
        ((0, 10, 640, 8), ConfigError, "image size must be positive"),
        ((10, 10, 640, 0), ConfigError, "divisor must be >= 1"),
        ((100, 100, 4, 8), ConfigError, "max_dim must be >= divisor"),
        ((1000, 6, 640, 8), SceneError, "too thin"),
        ((2000, 20, 640, 8), SceneError, "too thin"),  # 20 * 640 / 2000 = 6 < 8
    ],
)
def test_processed_size_refusals(args, error, words) -> None:
    with pytest.raises(error, match=words):
        processed_size(*args)


# ---------------------------------------------------------------- prepare_view


def _project(camera: Camera, point: np.ndarray) -> tuple[np.ndarray, float]:
    """Pixel (u, v) and depth of a (3,) world point."""
    uvw = camera.projection() @ np.append(point, 1.0)
    return uvw[:2] / uvw[2], float(uvw[2])


def _blob(width: int, height: int, centre: np.ndarray, sigma: float) -> np.ndarray:
    """(H, W, 3) uint8 Gaussian spot on a grey background; integer coordinates are pixel centres."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    spot = 40.0 + 180.0 * np.exp(-((u - centre[0]) ** 2 + (v - centre[1]) ** 2) / (2.0 * sigma**2))
    return np.repeat(np.round(spot).astype(np.uint8)[:, :, None], 3, axis=2)


def _centroid(image: np.ndarray) -> np.ndarray:
    """(u, v) centroid of the spot above the background of 40, pixel centres at integers."""
    weight = image[:, :, 0].astype(np.float64) - 40.0
    v, u = np.mgrid[0 : image.shape[0], 0 : image.shape[1]]
    return np.array([(weight * u).sum(), (weight * v).sum()]) / weight.sum()


@pytest.mark.parametrize(
    ("size", "max_dim", "expected"),
    [
        ((64, 48), 32, (32, 24)),  # sx = sy = 1/2
        ((50, 30), 64, (48, 24)),  # no downscale, floor only: sx = 0.96, sy = 0.8
        ((80, 60), 40, (40, 24)),  # 40x30 then floor: sx = 0.5, sy = 0.4
        ((40, 30), 32, (32, 24)),  # sx = sy = 0.8
    ],
)
def test_prepare_view_keeps_a_projected_point_on_its_pixel(tmp_path: Path, size, max_dim, expected) -> None:
    """A spot drawn where a 3D point projects stays where the scaled camera projects it."""
    written = write_scene(tmp_path / "s", size=size)
    original = written.cameras[0]
    point = np.array([0.2, -0.1, 0.15])
    uv, depth = _project(original, point)
    assert 8 < uv[0] < size[0] - 8 and 8 < uv[1] < size[1] - 8
    write_png(written.image_paths[0], _blob(*size, uv, sigma=3.0))
    scene = load_scene(written.root)

    image, camera = prepare_view(scene, 0, max_dim)

    assert image.dtype == np.uint8
    assert image.shape == (expected[1], expected[0], 3)
    sx, sy = expected[0] / size[0], expected[1] / size[1]
    uv_scaled, depth_scaled = _project(camera, point)
    # hand-computed: pixel centres map as (u + 0.5) s - 0.5; the depth does not change
    np.testing.assert_allclose(uv_scaled, [(uv[0] + 0.5) * sx - 0.5, (uv[1] + 0.5) * sy - 0.5], atol=1e-9)
    assert depth_scaled == pytest.approx(depth)
    # the resampled pixels agree with the camera to a hundredth of a pixel
    np.testing.assert_allclose(_centroid(image), uv_scaled, atol=0.01)


def test_prepare_view_changes_only_K(tmp_path: Path) -> None:
    written = write_scene(tmp_path / "s", size=(64, 48))
    scene = load_scene(written.root)
    _, camera = prepare_view(scene, 1, 32)
    original = scene.camera(1)
    np.testing.assert_array_equal(camera.cam_T_world, original.cam_T_world)
    assert (camera.depth_min, camera.depth_max) == (original.depth_min, original.depth_max)
    np.testing.assert_allclose(camera.K[0, 0], original.K[0, 0] / 2)
    np.testing.assert_allclose(camera.K[1, 1], original.K[1, 1] / 2)
    np.testing.assert_array_equal(camera.K[2], [0, 0, 1])


def test_prepare_view_without_resizing_returns_the_stored_pixels(tmp_path: Path) -> None:
    written = write_scene(tmp_path / "s", size=(32, 24))
    scene = load_scene(written.root)
    image, camera = prepare_view(scene, 2, 640)
    np.testing.assert_array_equal(image, written.images[2])
    assert camera is scene.camera(2)


def test_prepare_view_downscale_is_antialiased(tmp_path: Path) -> None:
    """A one-pixel checkerboard halved must become flat grey, not a picked-out pattern."""
    written = write_scene(tmp_path / "s", size=(64, 48))
    checker = ((np.indices((48, 64)).sum(axis=0) % 2) * 255).astype(np.uint8)
    write_png(written.image_paths[0], np.repeat(checker[:, :, None], 3, axis=2))
    image, _ = prepare_view(load_scene(written.root), 0, 32)
    inner = image[2:-2, 2:-2].astype(np.float64)
    assert abs(inner.mean() - 127.5) < 3.0
    assert inner.std() < 3.0


def test_views_of_different_sizes_get_their_own_size(tmp_path: Path) -> None:
    written = write_scene(tmp_path / "s", size=(64, 48), sizes={1: (48, 64), 2: (40, 40)})
    scene = load_scene(written.root)
    shapes = {v: prepare_view(scene, v, 32)[0].shape for v in scene.view_ids}
    assert shapes == {0: (24, 32, 3), 1: (32, 24, 3), 2: (32, 32, 3), 3: (24, 32, 3)}


def test_prepare_view_refusals(tmp_path: Path) -> None:
    written = write_scene(tmp_path / "s", size=(64, 48))
    scene = load_scene(written.root)
    with pytest.raises(SceneError, match="view 9 is not in the scene"):
        prepare_view(scene, 9, 32)
    with pytest.raises(ConfigError, match="max_dim"):
        prepare_view(scene, 0, 4)
    write_png(written.image_paths[3], np.zeros((40, 64, 3), np.uint8))
    with pytest.raises(SceneError) as info:
        prepare_view(scene, 3, 32)
    assert str(info.value).startswith(f"{written.image_paths[3]}:")
    assert "reload the scene" in str(info.value)


def test_prepare_view_too_thin_image_names_the_file(tmp_path: Path) -> None:
    written = write_scene(tmp_path / "s", size=(64, 8), sizes={0: (64, 8)})
    scene = load_scene(written.root)
    with pytest.raises(SceneError) as info:
        prepare_view(scene, 0, 32)
    assert str(info.value).startswith(f"{written.image_paths[0]}:")
    assert "too thin" in str(info.value)
