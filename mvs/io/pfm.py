"""PFM (portable float map) read and write.

Format: ``Pf`` (one channel) or ``PF`` (three channels), then ``W H``, then a scale whose sign gives
the byte order (negative = little endian), then float32 rows stored bottom-to-top.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from mvs.errors import MVSError


class PFMError(MVSError):
    """A PFM file is malformed."""


def _read_token_line(f, path: Path) -> str:
    line = f.readline()
    if not line:
        raise PFMError(f"{path}: truncated PFM header")
    return line.decode("latin-1").strip()


def read_pfm(path: str | os.PathLike) -> np.ndarray:
    """Read a PFM file.

    Returns:
        float32 array of shape (H, W) for ``Pf`` or (H, W, 3) for ``PF``, top row first.

    Raises:
        PFMError: naming the file and what is wrong.
    """
    path = Path(path)
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise PFMError(f"{path}: cannot open PFM file ({exc})") from exc
    with f:
        magic = _read_token_line(f, path)
        if magic not in ("Pf", "PF"):
            raise PFMError(f"{path}: not a PFM file (magic {magic!r}, expected 'Pf' or 'PF')")
        channels = 1 if magic == "Pf" else 3
        dims = _read_token_line(f, path).split()
        if len(dims) == 1:  # some writers put W and H on separate lines
            dims.append(_read_token_line(f, path))
        if len(dims) != 2:
            raise PFMError(f"{path}: malformed PFM header (size line {' '.join(dims)!r}, expected 'W H')")
        try:
            width, height = int(dims[0]), int(dims[1])
            scale = float(_read_token_line(f, path))
        except ValueError as exc:
            raise PFMError(f"{path}: malformed PFM header ({exc})") from exc
        if width <= 0 or height <= 0 or scale == 0 or not math.isfinite(scale):
            raise PFMError(f"{path}: invalid PFM size {width}x{height} or scale {scale}")
        dtype = "<f4" if scale < 0 else ">f4"
        count = width * height * channels
        raw = f.read(count * 4)
    if len(raw) != count * 4:
        raise PFMError(f"{path}: truncated PFM data ({len(raw)} of {count * 4} bytes for {width}x{height}x{channels})")
    data = np.frombuffer(raw, dtype=dtype)
    shape = (height, width) if channels == 1 else (height, width, 3)
    return np.flipud(data.reshape(shape)).astype(np.float32)


def write_pfm(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write a float image of shape (H, W) or (H, W, 3) as little-endian PFM, atomically."""
    image = np.asarray(image, dtype=np.float32)
    if image.ndim == 2:
        magic = b"Pf"
    elif image.ndim == 3 and image.shape[2] == 3:
        magic = b"PF"
    else:
        raise PFMError(f"{path}: cannot write an array of shape {image.shape} as PFM (expected H W or H W 3)")
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(magic + b"\n")
        f.write(f"{image.shape[1]} {image.shape[0]}\n".encode())
        f.write(b"-1\n")
        f.write(np.ascontiguousarray(np.flipud(image)).astype("<f4").tobytes())
    os.replace(tmp, path)
