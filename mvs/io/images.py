"""Scene images: read as 8-bit RGB, measure cheaply, write PNG previews.

Convention: pixels are returned as stored in the file. EXIF orientation is NOT applied, because
the cameras of an MVSNet scene are calibrated on the stored pixel grid (COLMAP and the MVSNet
converters read raw pixels too); rotating the pixels would silently break ``K``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from PIL import Image, ImageFile

from mvs.check import check_shape
from mvs.errors import SceneError, ShapeError

# Pillow errors that mean "this file is not a complete image": truncation and bad data raise
# OSError (UnidentifiedImageError is one), broken PNG chunks SyntaxError, odd headers ValueError.
_DECODE_ERRORS = (OSError, SyntaxError, ValueError, Image.DecompressionBombError)

# 16-bit greyscale modes; Pillow's convert("RGB") would clip them at 255 instead of rescaling.
_SIXTEEN_BIT_MODES = ("I;16", "I;16L", "I;16B", "I;16N")


def _to_rgb8(im: Image.Image, path: Path) -> np.ndarray:
    """(H, W, 3) uint8 pixels of a decoded Pillow image of any common mode."""
    if im.mode == "RGB":
        return np.asarray(im, dtype=np.uint8)
    if im.mode in _SIXTEEN_BIT_MODES or im.mode == "I":
        grey = np.asarray(im).astype(np.int64)
        if grey.min(initial=0) < 0 or grey.max(initial=0) > 65535:
            raise SceneError(
                f"{path}: integer image (mode {im.mode}) has values outside 0..65535 "
                f"({grey.min()}..{grey.max()}); expected an 8- or 16-bit image"
            )
        grey8 = np.round(grey / 257.0).astype(np.uint8)
        return np.repeat(grey8[:, :, None], 3, axis=2)
    if im.mode == "F":
        raise SceneError(f"{path}: floating-point image (mode F) is not a photograph; expected 8- or 16-bit")
    # L, LA, P, PA, RGBA, CMYK, YCbCr, 1, ...: Pillow drops alpha and expands palettes.
    return np.asarray(im.convert("RGB"), dtype=np.uint8)


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image fully and return it as 8-bit RGB.

    Greyscale is repeated over three channels; alpha is dropped; palettes are expanded; 16-bit
    greyscale is rescaled to 8 bits. The whole file is decoded here, so a truncated file fails
    now rather than later (Pillow decodes lazily; ``ImageFile.LOAD_TRUNCATED_IMAGES`` must stay
    False and is checked).

    Args:
        path: a JPEG, PNG or other format Pillow reads.

    Returns:
        (H, W, 3) uint8 array, rows top to bottom.

    Raises:
        SceneError: the file is missing, unreadable, truncated or of an unsupported mode;
            the message names the file.
    """
    path = Path(path)
    if ImageFile.LOAD_TRUNCATED_IMAGES:
        raise SceneError(
            f"{path}: PIL.ImageFile.LOAD_TRUNCATED_IMAGES is True, so truncated images would be "
            "accepted with grey holes; something in this process changed it, set it back to False"
        )
    try:
        with Image.open(path) as im:
            im.load()
            return _to_rgb8(im, path)
    except FileNotFoundError as exc:
        raise SceneError(f"{path}: image file does not exist") from exc
    except _DECODE_ERRORS as exc:
        raise SceneError(f"{path}: cannot decode image, the file is unreadable or truncated ({exc})") from exc


def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """The ``(W, H)`` of an image from its header only (cheap; does not detect truncation).

    Raises:
        SceneError: the file is missing or not an image Pillow recognises; names the file.
    """
    path = Path(path)
    try:
        with Image.open(path) as im:
            width, height = im.size
    except FileNotFoundError as exc:
        raise SceneError(f"{path}: image file does not exist") from exc
    except _DECODE_ERRORS as exc:
        raise SceneError(f"{path}: cannot read image header ({exc})") from exc
    return int(width), int(height)


def write_png(path: str | os.PathLike, array: np.ndarray) -> None:
    """Write an 8-bit image as PNG, atomically (a temporary file renamed into place).

    Args:
        path: destination; its suffix does not matter, the format is always PNG.
        array: (H, W) grey, (H, W, 3) RGB or (H, W, 4) RGBA, dtype uint8.

    Raises:
        ShapeError: the array has another shape or dtype.
    """
    path = Path(path)
    array = np.asarray(array)
    if array.ndim == 2:
        check_shape(array, "H W", "array")
    else:
        check_shape(array, "H W C", "array")
        if array.shape[2] not in (3, 4):
            raise ShapeError(f"array: expected shape (H W), (H W 3) or (H W 4), got {array.shape}")
    if array.dtype != np.uint8:
        raise ShapeError(f"array: expected dtype uint8 for {path}, got {array.dtype}")
    if array.shape[0] == 0 or array.shape[1] == 0:
        raise ShapeError(f"array: cannot write an empty image of shape {array.shape} to {path}")
    tmp = path.with_name(path.name + ".tmp")
    Image.fromarray(np.ascontiguousarray(array)).save(tmp, format="PNG")
    os.replace(tmp, path)
