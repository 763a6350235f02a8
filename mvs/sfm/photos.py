"""The photos of a folder: names, sizes and the EXIF focal length when the camera recorded one.

A photo is a JPEG or PNG file directly in the folder (or in its ``images/`` subfolder, the layout
of a scene uploaded to the service). Only headers are read here; nothing needs pycolmap.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from PIL import Image, UnidentifiedImageError

from mvs.errors import SfmError

PHOTO_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]{0,200}\.(jpg|jpeg|png)$", re.IGNORECASE)
"""Names accepted for photos: letters, digits, ``._+-``, a JPEG or PNG extension (no spaces, no folders)."""
MIN_PHOTOS = 3
"""Fewest photos structure from motion can work with (two give a pair, three are needed to check it)."""

_EXIF_IFD = 0x8769
_FOCAL_LENGTH = 0x920A
_FOCAL_35MM = 0xA405
_FOCAL_PLANE_X_RES = 0xA20E
_FOCAL_PLANE_UNIT = 0xA210
_MM_PER_UNIT = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}
FULL_FRAME_DIAGONAL_MM = (36.0**2 + 24.0**2) ** 0.5


@dataclass(frozen=True)
class Photo:
    """One photo: its file name, path, size in pixels and EXIF focal length in pixels (None: not recorded)."""

    name: str
    path: Path
    width: int
    height: int
    exif_focal_px: float | None


def exif_focal_px(image: Image.Image) -> float | None:
    """Focal length in pixels of an opened image from its EXIF tags, None when they do not give it.

    ``FocalLengthIn35mmFilm`` is the focal length of the same field of view on a 36 x 24 mm frame,
    so it scales with the diagonal: ``f_px = f35 / 43.27 mm * diagonal_px``. Else ``FocalLength``
    in mm with ``FocalPlaneXResolution`` (pixels per unit of the sensor) gives ``f_mm * res / mm_per_unit``.
    """
    try:
        exif = image.getexif()
        ifd = exif.get_ifd(_EXIF_IFD)
    except (OSError, ValueError, SyntaxError):
        return None
    tags = {**dict(exif), **dict(ifd)}
    width, height = image.size
    f35 = tags.get(_FOCAL_35MM)
    if f35 and float(f35) > 0:
        return float(f35) / FULL_FRAME_DIAGONAL_MM * (width**2 + height**2) ** 0.5
    focal, res, unit = tags.get(_FOCAL_LENGTH), tags.get(_FOCAL_PLANE_X_RES), tags.get(_FOCAL_PLANE_UNIT, 2)
    if focal and res and float(focal) > 0 and float(res) > 0 and unit in _MM_PER_UNIT:
        return float(focal) * float(res) / _MM_PER_UNIT[unit]
    return None


def photo_folder(folder: Path) -> Path:
    """The folder holding the photos: ``folder`` itself, or its ``images/`` when it has no photos of its own."""
    if not folder.is_dir():
        raise SfmError(f"{folder}: not a folder of photos")
    own = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in (".jpg", ".jpeg", ".png")]
    if not own and (folder / "images").is_dir():
        return folder / "images"
    return folder


def list_photos(folder: str | Path, min_photos: int = MIN_PHOTOS) -> list[Photo]:
    """The photos of ``folder`` (see :func:`photo_folder`), sorted by name, each opened to read its header.

    Raises:
        SfmError: fewer than ``min_photos`` photos, a name outside :data:`PHOTO_NAME`, a file that is
            not a readable JPEG or PNG, or sub-folders (the photos must be in one folder).
    """
    root = photo_folder(Path(folder))
    photos, bad_names, unreadable = [], [], []
    for path in sorted(root.iterdir()):
        if path.is_dir() or path.suffix.lower() not in (".jpg", ".jpeg", ".png"):
            continue
        if not PHOTO_NAME.match(path.name):
            bad_names.append(path.name)
            continue
        try:
            with Image.open(path) as image:
                photos.append(Photo(path.name, path, image.width, image.height, exif_focal_px(image)))
        except (OSError, UnidentifiedImageError, SyntaxError, ValueError) as exc:
            unreadable.append(f"{path.name} ({exc})")
    if bad_names:
        raise SfmError(
            f"{root}: photo name(s) {', '.join(bad_names[:10])} are not accepted; use letters, digits and "
            "'._+-' only, ending in .jpg, .jpeg or .png"
        )
    if unreadable:
        raise SfmError(f"{root}: cannot read photo(s) {'; '.join(unreadable[:10])}")
    if len(photos) < min_photos:
        raise SfmError(
            f"{root}: found {len(photos)} JPEG/PNG photo(s); structure from motion needs at least {min_photos} "
            "overlapping photos of the scene"
        )
    return photos
