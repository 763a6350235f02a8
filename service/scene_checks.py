"""Checks of an uploaded scene that run before the engine's loader decodes anything: every file
belongs to a view the scene has, image sizes read from their headers against the pixel limit,
ground-truth PFM headers against their file lengths, and (after loading) each camera against the
size of its image.

The engine's ``mvs.scene.load_scene`` decodes every image in full; an image of 13000x13000 pixels
compressed to 160 KB would cost gigabytes there, so the header is read first (by this module: Pillow
refuses to open an image far past its own limit, without saying its size).
"""

from __future__ import annotations

import re
import struct
from pathlib import Path

from mvs.scene import Scene
from service.errors import InvalidScene, PayloadTooLarge
from service.store.jobstore import FileEntry

_VIEW_FILE = re.compile(r"^(images|cams|gt_depths)/(\d{8})(?:_cam)?\.\w+$")
_PFM_HEADER_BYTES = 256
CENTRE_TOLERANCE = 0.25
"""A principal point more than this fraction of the image size away from the image centre means the
camera was calibrated for another image size."""


def view_of(path: str) -> tuple[str, int] | None:
    """(folder, view id) of a per-view scene file, None for pair.txt and gt_points.ply."""
    match = _VIEW_FILE.match(path)
    return (match.group(1), int(match.group(2))) if match else None


def check_view_files(entries: list[FileEntry]) -> None:
    """Refuse images not named by view id (a photo name is for scenes without cameras) and
    ground-truth depth maps for views the scene has no image of (cameras without an image are refused
    by the engine's loader, naming both).

    Raises:
        InvalidScene: naming the files and the views.
    """
    unnamed = [e.path for e in entries if e.path.startswith("images/") and view_of(e.path) is None]
    if unnamed:
        shown = ", ".join(unnamed[:5]) + (f" and {len(unnamed) - 5} more" if len(unnamed) > 5 else "")
        raise InvalidScene(
            f"{shown}: a scene with cameras (cams/, pair.txt) names its images by view id "
            "(images/{id:08d}.jpg|png); rename them, or send photos alone, without cams/ and pair.txt"
        )
    images = {view_of(e.path)[1] for e in entries if e.path.startswith("images/")}  # type: ignore[index]
    stray = [e.path for e in entries if e.path.startswith("gt_depths/") and view_of(e.path)[1] not in images]  # type: ignore[index]
    if stray:
        shown = ", ".join(stray[:5]) + (f" and {len(stray) - 5} more" if len(stray) > 5 else "")
        raise InvalidScene(
            f"{shown}: ground-truth depth for views the scene has no image of; remove the file(s) or add the images"
        )


_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def header_size(path: Path) -> tuple[int, int]:
    """(W, H) of a PNG or JPEG from its header alone (Pillow refuses to even open an image far past
    its own pixel limit, so the size is read here).

    Raises:
        ValueError: not a PNG or JPEG header this can read.
    """
    with open(path, "rb") as f:
        head = f.read(24)
        if head.startswith(b"\x89PNG\r\n\x1a\n"):
            if head[12:16] != b"IHDR":
                raise ValueError("the PNG does not start with its IHDR chunk")
            return struct.unpack(">II", head[16:24])
        if not head.startswith(b"\xff\xd8"):
            raise ValueError("neither a PNG nor a JPEG")
        f.seek(2)
        while True:
            marker = f.read(2)
            if len(marker) < 2 or marker[0] != 0xFF:
                raise ValueError("no frame header found in the JPEG")
            if marker[1] in (0xD8, 0x01) or 0xD0 <= marker[1] <= 0xD7:
                continue
            length = struct.unpack(">H", f.read(2))[0]
            if marker[1] in _JPEG_SOF:
                height, width = struct.unpack(">xHH", f.read(5))
                return width, height
            f.seek(length - 2, 1)


def check_image_headers(scene_dir: Path, entries: list[FileEntry], max_pixels: int) -> dict[str, tuple[int, int]]:
    """The (W, H) of every image, from its header, each at most ``max_pixels`` pixels.

    Raises:
        PayloadTooLarge: an image above the limit (named with its size).
        InvalidScene: an image whose header cannot be read.
    """
    sizes = {}
    for entry in entries:
        if not entry.path.startswith("images/"):
            continue
        try:
            width, height = header_size(scene_dir / entry.path)
        except (ValueError, struct.error) as exc:
            raise InvalidScene(f"{entry.path}: cannot read the image header ({exc})") from None
        if width * height > max_pixels:
            raise PayloadTooLarge(
                f"{entry.path}: {width}x{height} pixels ({width * height}), above the limit of {max_pixels} "
                "pixels per image (NR2_MAX_IMAGE_PIXELS); downscale the images and scale their cameras"
            )
        sizes[entry.path] = (width, height)
    return sizes


def pfm_header(head: bytes) -> tuple[int, int, int, int]:
    """(channels, W, H, header bytes) of a PFM file from its first bytes.

    >>> pfm_header(b"Pf\\n4 2\\n-1.0\\n" + bytes(32))
    (1, 4, 2, 12)

    Raises:
        ValueError: not a PFM header.
    """
    lines = head.split(b"\n", 3)
    if len(lines) < 4:
        raise ValueError("truncated PFM header")
    magic, dims, scale = (line.strip() for line in lines[:3])
    if magic not in (b"Pf", b"PF"):
        raise ValueError(f"magic {magic[:8]!r}, expected Pf or PF")
    parts = dims.split()
    if len(parts) != 2 or not all(p.isdigit() and len(p) <= 9 for p in parts):
        raise ValueError(f"size line {dims[:40]!r}, expected 'W H'")
    float(scale)
    width, height = int(parts[0]), int(parts[1])
    return (1 if magic == b"Pf" else 3), width, height, sum(len(line) + 1 for line in lines[:3])


def check_gt_depths(scene_dir: Path, entries: list[FileEntry], max_pixels: int) -> None:
    """Every ``gt_depths/*.pfm`` is a one-channel PFM whose header agrees with its length.

    Raises:
        InvalidScene: naming the file, what its header says and how long it is.
        PayloadTooLarge: a depth map above the pixel limit.
    """
    for entry in entries:
        if not entry.path.startswith("gt_depths/"):
            continue
        with open(scene_dir / entry.path, "rb") as f:
            head = f.read(_PFM_HEADER_BYTES)
        try:
            channels, width, height, header = pfm_header(head)
        except ValueError as exc:
            raise InvalidScene(f"{entry.path}: not a readable PFM depth map ({exc})") from None
        if channels != 1 or width == 0 or height == 0:
            raise InvalidScene(f"{entry.path}: a depth map is a one-channel PFM ('Pf') of at least 1x1 pixels")
        expected = header + 4 * width * height
        if entry.size != expected:
            raise InvalidScene(
                f"{entry.path}: its header says {width}x{height} pixels ({expected} bytes with the header), "
                f"but the file has {entry.size} bytes; the file is truncated or its header is wrong"
            )
        if width * height > max_pixels:
            raise PayloadTooLarge(
                f"{entry.path}: {width}x{height} pixels, above the limit of {max_pixels} pixels per image"
            )


def check_cameras_fit_images(scene: Scene) -> None:
    """Each camera's principal point lies near the centre of its image.

    Raises:
        InvalidScene: naming the view, the image size, the size the camera fits and the fix.
    """
    problems = []
    for view_id, view in sorted(scene.views.items()):
        width, height = view.image_size
        cx, cy = float(view.camera.K[0, 2]), float(view.camera.K[1, 2])
        if abs(cx + 0.5 - width / 2) <= CENTRE_TOLERANCE * width and abs(cy + 0.5 - height / 2) <= (
            CENTRE_TOLERANCE * height
        ):
            continue
        fit_w, fit_h = round(2 * cx + 1), round(2 * cy + 1)
        scale = width / fit_w if fit_w > 0 else float("nan")
        problems.append(
            f"view {view_id}: images/{view.image_path.name} is {width}x{height} but the principal point "
            f"({cx:.6g}, {cy:.6g}) of cams/{view_id:08d}_cam.txt fits an image of about {fit_w}x{fit_h}; "
            f"resize the image to {fit_w}x{fit_h}, or multiply the first two rows of its intrinsic matrix "
            f"by {scale:.4g}"
        )
    if problems:
        raise InvalidScene("; ".join(problems[:5]) + (f"; and {len(problems) - 5} more" if len(problems) > 5 else ""))
