"""Strecha-style ``*.camera`` files (Strecha et al., CVPR 2008; fountain-P11, Herz-Jesu, ...).

One file per image, named after it (``0000.jpg.camera`` for ``0000.jpg``), 9 lines::

    k11 k12 k13        K, 3 lines
    k21 k22 k23
    k31 k32 k33
    d1 d2 d3           radial distortion (must be ~0: the images are undistorted)
    r11 r12 r13        R, 3 lines: camera -> world rotation
    r21 r22 r23
    r31 r32 r33
    cx cy cz           C: camera centre in world coordinates
    width height

Convention: R and C are camera-to-world, x_cam = R^T (X - C), so ``cam_T_world = [R^T | -R^T C]``.
Units are those of the data set (metres for Strecha's). Pixel coordinates: integers at pixel centres.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mvs.errors import CameraError, SceneError
from mvs.importers.calibrated_image import CalibratedImage, check_image_size, rigid_transform
from mvs.importers.scene_writer import ImportOptions, ImportResult, SceneGeometry, write_imported_scene

CAMERA_SUFFIX = ".camera"
MAX_DISTORTION = 1e-9
"""Largest |distortion coefficient| accepted: the format's images are meant to be undistorted."""
IMAGE_FOLDERS = ("images", ".")


def read_camera_file(path: str | Path) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """Read one ``.camera`` file.

    Returns:
        ``(K, cam_T_world, (width, height))``: (3, 3) intrinsics, (4, 4) world -> camera, image size.

    Raises:
        SceneError: a missing line or a value that is not a number.
        CameraError: a non-zero distortion or an impossible camera.
    """
    path = Path(path)
    try:
        lines = [ln.split() for ln in path.read_text(encoding="utf-8").splitlines()]
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"{path}: cannot read camera file ({exc})") from exc
    rows = [(n, tokens) for n, tokens in enumerate(lines, 1) if tokens]
    layout = [3, 3, 3, 3, 3, 3, 3, 3, 2]
    what = ["K row 1", "K row 2", "K row 3", "distortion", "R row 1", "R row 2", "R row 3", "centre C", "width height"]
    if len(rows) < len(layout):
        raise SceneError(f"{path}: expected 9 lines (K, distortion, R, centre, size), got {len(rows)} non-empty lines")
    values = []
    for (n, tokens), count, name in zip(rows, layout, what, strict=False):
        if len(tokens) != count:
            raise SceneError(f"{path}:{n}: {name} needs {count} numbers, got {len(tokens)}: {' '.join(tokens)!r}")
        try:
            values.append([float(t) for t in tokens])
        except ValueError:
            raise SceneError(f"{path}:{n}: {name}: cannot parse {' '.join(tokens)!r} as numbers") from None
    K = np.asarray(values[0:3])
    distortion = np.asarray(values[3])
    world_R_cam = np.asarray(values[4:7])
    center = np.asarray(values[7])
    width, height = values[8]
    if np.abs(distortion).max() > MAX_DISTORTION:
        raise CameraError(
            f"{path}:{rows[3][0]}: radial distortion {distortion.tolist()} is not zero; nr2 needs undistorted "
            "images and a pinhole camera (undistort them, e.g. with COLMAP or OpenCV, and write zeros here)"
        )
    if width != int(width) or height != int(height) or width < 1 or height < 1:
        raise SceneError(f"{path}:{rows[8][0]}: image size must be two positive integers, got {width} {height}")
    cam_R_world = world_R_cam.T
    cam_T_world = rigid_transform(cam_R_world, -cam_R_world @ center)
    return K, cam_T_world, (int(width), int(height))


def _find_image(camera_path: Path, root: Path, image_dir: Path | None) -> Path:
    name = camera_path.name[: -len(CAMERA_SUFFIX)]
    folders = [image_dir] if image_dir is not None else [camera_path.parent, *(root / f for f in IMAGE_FOLDERS)]
    for folder in folders:
        if (folder / name).is_file():
            return folder / name
    raise SceneError(
        f"{camera_path}: image {name} not found in {', '.join(str(f) for f in folders)}; pass the image folder"
    )


def read_strecha(src: str | Path, image_dir: str | Path | None = None) -> list[CalibratedImage]:
    """Every ``*.camera`` file under ``src`` with its image, sorted by image name.

    Images are looked for in ``image_dir`` if given, else beside the camera file, in ``src/images``
    and in ``src``.

    Raises:
        SceneError: no camera files, a missing image, a malformed file.
        CameraError: distortion, an impossible camera, an image of another size than its camera's.
    """
    root = Path(src)
    if not root.is_dir():
        what = "is a file, not a folder of *.camera files" if root.exists() else "no such folder"
        raise SceneError(f"{root}: {what}")
    cameras = sorted(root.rglob(f"*{CAMERA_SUFFIX}"), key=lambda p: p.name)
    if not cameras:
        raise SceneError(f"{root}: no *{CAMERA_SUFFIX} files found (expected e.g. 0000.jpg.camera per image)")
    out = []
    for camera_path in cameras:
        K, cam_T_world, (width, height) = read_camera_file(camera_path)
        image_path = _find_image(camera_path, root, None if image_dir is None else Path(image_dir))
        check_image_size(image_path, width, height, str(camera_path))
        image = CalibratedImage(image_path.name, image_path, K, cam_T_world, width, height)
        image.validate(str(camera_path))
        out.append(image)
    return out


def import_strecha(
    src: str | Path,
    out_dir: str | Path,
    options: ImportOptions | None = None,
    *,
    image_dir: str | Path | None = None,
    box: tuple[np.ndarray, np.ndarray] | None = None,
    depth_range: tuple[float, float] | None = None,
) -> ImportResult:
    """Convert a folder of Strecha-style ``.camera`` files and their images into an MVSNet scene.

    The format has no points and no bounding box: without ``box`` or ``depth_range`` the range is a
    wide guess around the point the cameras converge on (the result carries a warning).

    Raises:
        SceneError, CameraError, ConfigError: as :func:`read_strecha` and
            :func:`mvs.importers.scene_writer.write_imported_scene`.
    """
    images = read_strecha(src, image_dir)
    geometry = SceneGeometry(
        box_min=None if box is None else box[0],
        box_max=None if box is None else box[1],
        depth_range=depth_range,
    )
    return write_imported_scene(
        images, geometry, out_dir, options or ImportOptions(), source_format="strecha", source=str(src)
    )
