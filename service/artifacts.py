"""Result files as the API serves them: depth maps in three formats, byte ranges, ETags."""

from __future__ import annotations

import io
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from service.errors import RangeNotSatisfiable

_RANGE = re.compile(r"^bytes=(\d*)-(\d*)$")


@dataclass(frozen=True)
class ByteRange:
    """Bytes ``start`` to ``end`` inclusive, as in a Content-Range header."""

    start: int
    end: int

    @property
    def length(self) -> int:
        return self.end - self.start + 1

    def content_range(self, size: int) -> str:
        return f"bytes {self.start}-{self.end}/{size}"


def parse_range(header: str | None, size: int) -> ByteRange | None:
    """The single range a ``Range`` header asks for; None to send the whole object.

    Several ranges, or a header in another unit, are answered with the whole object (which
    RFC 9110 allows); a range that starts past the end is an error.

    Raises:
        RangeNotSatisfiable: the range lies outside the object.
    """
    if not header:
        return None
    match = _RANGE.match(header.strip())
    if match is None:
        return None
    first, last = match.groups()
    if first == "" and last == "":
        return None
    if first == "":
        suffix = int(last)
        if suffix == 0:
            raise RangeNotSatisfiable(f"range {header!r}: an empty suffix range selects no bytes", size=size)
        return ByteRange(max(size - suffix, 0), size - 1) if size else None
    start = int(first)
    end = min(int(last), size - 1) if last else size - 1
    if start >= size or (last and int(last) < start):
        raise RangeNotSatisfiable(f"range {header!r} is outside the {size}-byte object", size=size)
    return ByteRange(start, end)


def pfm_to_array(data: bytes) -> np.ndarray:
    """(H, W) float32 depth (or confidence) of PFM bytes, top row first."""
    from mvs.io.pfm import read_pfm

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "map.pfm"
        path.write_bytes(data)
        return read_pfm(path)


def array_to_npy(values: np.ndarray) -> bytes:
    """NumPy ``.npy`` bytes of an (H, W) float32 map (any shape and dtype round-trips)."""
    out = io.BytesIO()
    np.save(out, values, allow_pickle=False)
    return out.getvalue()


def array_to_png16(values: np.ndarray) -> tuple[bytes, float, float]:
    """A 16-bit greyscale PNG of an (H, W) map, linear from its smallest to its largest finite
    positive value (0 = no value); returns the bytes and that range, to undo the scaling with
    ``value = lo + (pixel - 1) / 65534 * (hi - lo)``."""
    valid = np.isfinite(values) & (values > 0)
    lo = float(values[valid].min()) if valid.any() else 0.0
    hi = float(values[valid].max()) if valid.any() else 0.0
    scaled = np.zeros(values.shape, dtype=np.uint16)
    if hi > lo:
        scaled[valid] = (1 + np.round((values[valid] - lo) / (hi - lo) * 65534)).astype(np.uint16)
    elif valid.any():
        scaled[valid] = 1
    out = io.BytesIO()
    Image.fromarray(scaled).save(out, format="PNG")
    return out.getvalue(), lo, hi
