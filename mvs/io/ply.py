"""PLY point clouds: a binary writer and a reader for the vertex element of any PLY file.

Written files are ``binary_little_endian 1.0`` with one ``vertex`` element holding ``x y z`` (float32),
optionally ``nx ny nz`` (float32), and ``red green blue`` (uchar) — the names MeshLab, CloudCompare and
open3d read as colours. The reader accepts ASCII and both binary byte orders, any scalar property types,
colours named ``red green blue`` or ``r g b`` (integer 0..255, or float 0..1), and skips the other
elements as long as those written before ``vertex`` hold no list properties in a binary file.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from mvs.check import check_shape, check_shapes
from mvs.errors import MVSError

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}
_COLOUR_NAMES = (("red", "green", "blue"), ("r", "g", "b"))


class PLYError(MVSError):
    """A PLY file is malformed or holds no usable vertices."""


@dataclass(frozen=True)
class PointCloud:
    """Points with optional colours and normals.

    Attributes:
        points: (N, 3) float32 coordinates.
        colours: (N, 3) uint8 RGB, or None.
        normals: (N, 3) float32, or None.
    """

    points: np.ndarray
    colours: np.ndarray | None = None
    normals: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.points.shape[0])


def write_ply(
    path: str | os.PathLike, points: np.ndarray, colours: np.ndarray, normals: np.ndarray | None = None
) -> None:
    """Write a coloured point cloud as binary little-endian PLY, atomically.

    Args:
        path: destination file.
        points: (N, 3) coordinates, stored as float32.
        colours: (N, 3) uint8 RGB.
        normals: (N, 3) normals stored as float32, or None to leave them out.

    Raises:
        ShapeError: arrays of other shapes or lengths.
        PLYError: colours that are not uint8.
    """
    sizes = check_shapes([(points, "N 3", "points"), (colours, "N 3", "colours")])
    if normals is not None:
        check_shape(normals, "N 3", "normals", sizes)
    colours = np.asarray(colours)
    if colours.dtype != np.uint8:
        raise PLYError(f"{path}: colours must be uint8 RGB, got dtype {colours.dtype}")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    data = np.empty(sizes["N"], dtype=np.dtype(fields))
    for k, name in enumerate("xyz"):
        data[name] = points[:, k]
    if normals is not None:
        for k, name in enumerate(("nx", "ny", "nz")):
            data[name] = normals[:, k]
    for k, name in enumerate(("red", "green", "blue")):
        data[name] = colours[:, k]
    header = ["ply", "format binary_little_endian 1.0", "comment written by nr2", f"element vertex {sizes['N']}"]
    header += [f"property {'float' if t == '<f4' else 'uchar'} {name}" for name, t in fields]
    header += ["end_header"]
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(data.tobytes())
    os.replace(tmp, path)


@dataclass
class _Element:
    name: str
    count: int
    line: int
    scalars: list[tuple[str, str]]  # (name, numpy type code without byte order)
    has_list: bool = False


def _parse_header(f: BinaryIO, path: Path) -> tuple[str | None, list[_Element], int]:
    """The byte order (None for ASCII), the elements and the number of header lines."""
    first = f.readline()
    if first.strip() != b"ply":
        raise PLYError(f"{path}:1: not a PLY file (first line {first[:20]!r}, expected 'ply')")
    order: str | None = None
    seen_format = False
    elements: list[_Element] = []
    line_no = 1
    while True:
        raw = f.readline()
        line_no += 1
        if not raw:
            raise PLYError(f"{path}: header has no 'end_header' line")
        tokens = raw.decode("ascii", errors="replace").split()
        if not tokens or tokens[0] in ("comment", "obj_info"):
            continue
        key = tokens[0]
        if key == "end_header":
            break
        if key == "format":
            if len(tokens) != 3 or tokens[1] not in _FORMATS:
                raise PLYError(
                    f"{path}:{line_no}: unknown format line {raw.strip()!r}; expected one of {list(_FORMATS)}"
                )
            order, seen_format = _FORMATS[tokens[1]], True
        elif key == "element":
            if len(tokens) != 3 or not tokens[2].isdigit():
                raise PLYError(
                    f"{path}:{line_no}: malformed element line {raw.strip()!r}; expected 'element NAME COUNT'"
                )
            elements.append(_Element(tokens[1], int(tokens[2]), line_no, []))
        elif key == "property":
            if not elements:
                raise PLYError(f"{path}:{line_no}: property before any element")
            if len(tokens) == 5 and tokens[1] == "list":
                elements[-1].has_list = True
                continue
            if len(tokens) != 3 or tokens[1] not in _TYPES:
                raise PLYError(f"{path}:{line_no}: malformed property line {raw.strip()!r}")
            elements[-1].scalars.append((tokens[2], _TYPES[tokens[1]]))
        else:
            raise PLYError(f"{path}:{line_no}: unexpected header line {raw.strip()!r}")
    if not seen_format:
        raise PLYError(f"{path}: header has no 'format' line")
    return order, elements, line_no


def _columns(names: list[str], wanted: tuple[str, ...]) -> list[str] | None:
    return list(wanted) if all(w in names for w in wanted) else None


def read_ply(path: str | os.PathLike) -> PointCloud:
    """Read the vertices of a PLY file.

    Returns:
        The points (float32), and the colours and normals when the file has them.

    Raises:
        PLYError: naming the file, the header line and what is wrong (not a PLY, no ``x y z``, truncated data,
        an unsupported list element before the vertices).
    """
    path = Path(path)
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise PLYError(f"{path}: cannot open PLY file ({exc})") from exc
    with f:
        order, elements, header_lines = _parse_header(f, path)
        vertex_pos = next((i for i, e in enumerate(elements) if e.name == "vertex"), None)
        if vertex_pos is None:
            raise PLYError(f"{path}: no 'vertex' element in the header")
        vertex = elements[vertex_pos]
        names = [n for n, _ in vertex.scalars]
        if vertex.has_list or _columns(names, ("x", "y", "z")) is None:
            raise PLYError(f"{path}:{vertex.line}: the vertex element needs scalar properties x, y, z (got {names})")
        before = elements[:vertex_pos]
        if order is None:
            data = _read_ascii(f, path, vertex, sum(e.count for e in before), header_lines)
        else:
            offset = 0
            for e in before:
                if e.has_list:
                    raise PLYError(
                        f"{path}:{e.line}: element {e.name!r} with list properties comes before the vertices; "
                        "only files with the vertex element first (or before list elements) are supported"
                    )
                offset += e.count * np.dtype([(n, order + t) for n, t in e.scalars]).itemsize
            f.seek(offset, os.SEEK_CUR)
            dtype = np.dtype([(n, order + t) for n, t in vertex.scalars])
            buf = f.read(vertex.count * dtype.itemsize)
            if len(buf) != vertex.count * dtype.itemsize:
                raise PLYError(
                    f"{path}: truncated vertex data ({len(buf) // dtype.itemsize} of {vertex.count} vertices)"
                )
            data = np.frombuffer(buf, dtype=dtype)
    points = np.stack([data[c] for c in "xyz"], axis=1).astype(np.float32)
    normals = None
    if _columns(names, ("nx", "ny", "nz")):
        normals = np.stack([data[c] for c in ("nx", "ny", "nz")], axis=1).astype(np.float32)
    colours = None
    for wanted in _COLOUR_NAMES:
        cols = _columns(names, wanted)
        if cols:
            rgb = np.stack([data[c] for c in cols], axis=1)
            if rgb.dtype.kind == "f":
                rgb = np.clip(np.round(rgb * 255.0), 0, 255)
            colours = np.clip(rgb, 0, 255).astype(np.uint8)
            break
    return PointCloud(points=points, colours=colours, normals=normals)


def _read_ascii(f: BinaryIO, path: Path, vertex: _Element, skip_lines: int, header_lines: int) -> np.ndarray:
    """The vertex rows of an ASCII PLY, as a structured array."""
    rows = []
    for _ in range(skip_lines):
        f.readline()
    first_line = header_lines + skip_lines + 1
    for k in range(vertex.count):
        tokens = f.readline().split()
        if len(tokens) < len(vertex.scalars):
            raise PLYError(
                f"{path}:{first_line + k}: vertex {k} has {len(tokens)} values, expected {len(vertex.scalars)}"
            )
        rows.append(tokens[: len(vertex.scalars)])
    dtype = np.dtype([(n, t) for n, t in vertex.scalars])
    try:
        table = np.asarray(rows, dtype=np.float64).reshape(vertex.count, len(vertex.scalars))
    except ValueError as exc:
        raise PLYError(f"{path}:{first_line}: vertex values are not all numbers ({exc})") from exc
    data = np.empty(vertex.count, dtype=dtype)
    for k, (name, _) in enumerate(vertex.scalars):
        data[name] = table[:, k]
    return data
