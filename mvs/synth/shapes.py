"""Triangle meshes of primitive shapes, and their assembly into one ray-castable geometry.

Every mesh carries per-vertex normals: flat faces (boxes, prisms, caps) duplicate their corner
vertices so their normals stay flat, curved surfaces share vertices so that displacement and
shading stay smooth. Winding is counter-clockwise seen from outside, so a triangle's geometric
normal points out of a closed mesh.

Convention: all shapes are built in their own frame, centred at the origin with z up, and placed with
a ``world_T_obj`` (4, 4) rigid transform (optionally with a uniform scale).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mvs.check import check_shape, require
from mvs.errors import ConfigError
from mvs.synth.noise import fbm
from mvs.synth.raycast import RayScene, ray_scene


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh.

    Attributes:
        vertices: (N, 3) float64 positions.
        normals: (N, 3) float64 unit vertex normals (for smooth shading).
        triangles: (M, 3) int64 vertex indices, counter-clockwise seen from the normal side.
        closed: True when the mesh bounds a solid (a camera must never be inside it).
    """

    vertices: np.ndarray
    normals: np.ndarray
    triangles: np.ndarray
    closed: bool = True

    def transformed(self, world_T_obj: np.ndarray) -> Mesh:
        """The mesh moved by a (4, 4) similarity transform (rotation, uniform scale, translation)."""
        check_shape(world_T_obj, "4 4", "world_T_obj")
        A = world_T_obj[:3, :3]
        normals = self.normals @ np.linalg.inv(A)  # inverse-transpose, applied to row vectors
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        vertices = self.vertices @ A.T + world_T_obj[:3, 3]
        return Mesh(vertices, normals, self.triangles, self.closed)

    def flipped(self) -> Mesh:
        """The same surface seen from the other side (e.g. a box turned into a room)."""
        return Mesh(self.vertices, -self.normals, self.triangles[:, ::-1].copy(), self.closed)


def rotation(axis: Sequence[float], angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` radians about ``axis`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    skew = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(angle) * skew + (1.0 - np.cos(angle)) * (skew @ skew)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """(3, 3) rotation drawn uniformly from SO(3)."""
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose(R: np.ndarray | None = None, t: Sequence[float] = (0.0, 0.0, 0.0), scale: float = 1.0) -> np.ndarray:
    """(4, 4) ``world_T_obj`` = translation(t) @ rotation(R) @ scale."""
    world_T_obj = np.eye(4)
    world_T_obj[:3, :3] = (np.eye(3) if R is None else R) * scale
    world_T_obj[:3, 3] = t
    return world_T_obj


def flat_faces(faces: Sequence[np.ndarray], closed: bool = True) -> Mesh:
    """A flat-shaded mesh from convex planar polygons.

    Args:
        faces: each a (k, 3) array of corners, counter-clockwise seen from outside, k >= 3.
    """
    vertices, normals, triangles = [], [], []
    start = 0
    for face in faces:
        face = np.asarray(face, dtype=np.float64)
        n = np.cross(face[1] - face[0], face[2] - face[0])
        n /= np.linalg.norm(n)
        k = len(face)
        vertices.append(face)
        normals.append(np.repeat(n[None], k, axis=0))
        triangles.extend([start, start + i, start + i + 1] for i in range(1, k - 1))
        start += k
    return Mesh(np.concatenate(vertices), np.concatenate(normals), np.asarray(triangles, dtype=np.int64), closed)


def box(size: Sequence[float]) -> Mesh:
    """An axis-aligned box of ``size`` (sx, sy, sz), centred at the origin."""
    hx, hy, hz = (0.5 * float(s) for s in size)
    c = np.array([[x, y, z] for z in (-hz, hz) for y in (-hy, hy) for x in (-hx, hx)])
    quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    return flat_faces([c[list(q)] for q in quads])


def prism(width: float, depth: float, height: float) -> Mesh:
    """A gable-roof prism: base ``width`` (x) by ``depth`` (y) at z = 0, ridge along y at z = ``height``."""
    hx, hy = 0.5 * width, 0.5 * depth
    a, b, r = np.array([-hx, 0, 0]), np.array([hx, 0, 0]), np.array([0, 0, height])
    front, back = np.array([0, -hy, 0]), np.array([0, hy, 0])
    faces = [
        np.stack([a + front, b + front, r + front]),
        np.stack([b + back, a + back, r + back]),
        np.stack([b + front, b + back, r + back, r + front]),
        np.stack([a + back, a + front, r + front, r + back]),
        np.stack([a + front, a + back, b + back, b + front]),
    ]
    return flat_faces(faces)


def quad(width: float, depth: float) -> Mesh:
    """An open rectangle in the z = 0 plane, normal +z."""
    hx, hy = 0.5 * width, 0.5 * depth
    return flat_faces([np.array([[-hx, -hy, 0], [hx, -hy, 0], [hx, hy, 0], [-hx, hy, 0]])], closed=False)


def _grid_triangles(rows: int, cols: int, wrap_cols: bool, wrap_rows: bool = False) -> np.ndarray:
    """Two triangles per cell of a (rows, cols) vertex grid in row-major order."""
    r = np.arange(rows if wrap_rows else rows - 1)
    c = np.arange(cols if wrap_cols else cols - 1)
    r, c = np.meshgrid(r, c, indexing="ij")
    r1, c1 = (r + 1) % rows, (c + 1) % cols
    v00, v01, v10, v11 = r * cols + c, r * cols + c1, r1 * cols + c, r1 * cols + c1
    tris = np.stack([np.stack([v00, v01, v11], -1), np.stack([v00, v11, v10], -1)], axis=2)
    return tris.reshape(-1, 3).astype(np.int64)


def uv_sphere(radius: float = 1.0, n_lat: int = 16, n_lon: int = 24) -> Mesh:
    """A sphere with shared vertices (no seam), poles on the z axis."""
    theta = np.linspace(0.0, np.pi, n_lat + 1)[1:-1]
    phi = np.arange(n_lon) * (2.0 * np.pi / n_lon)
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    ring = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
    unit = np.concatenate([ring, [[0, 0, 1.0]], [[0, 0, -1.0]]])
    top, bottom = len(ring), len(ring) + 1
    # Rings run from the north pole down; the grid's cells then face inwards, so reverse them.
    body = np.ascontiguousarray(_grid_triangles(n_lat - 1, n_lon, wrap_cols=True)[:, ::-1])
    j = np.arange(n_lon)
    cap_top = np.stack([np.full(n_lon, top), j, (j + 1) % n_lon], -1)
    last = (n_lat - 2) * n_lon
    cap_bottom = np.stack([np.full(n_lon, bottom), last + (j + 1) % n_lon, last + j], -1)
    triangles = np.concatenate([body, cap_top, cap_bottom]).astype(np.int64)
    return Mesh(unit * radius, unit.copy(), triangles)


def cylinder(radius: float = 1.0, height: float = 1.0, n: int = 24) -> Mesh:
    """A capped cylinder along z, centred at the origin: smooth side, flat caps."""
    phi = np.arange(n) * (2.0 * np.pi / n)
    circle = np.stack([np.cos(phi), np.sin(phi), np.zeros(n)], -1)
    lo = circle * radius + [0, 0, -0.5 * height]
    hi = circle * radius + [0, 0, 0.5 * height]
    side = Mesh(np.concatenate([lo, hi]), np.concatenate([circle, circle]), _grid_triangles(2, n, wrap_cols=True))
    caps = flat_faces([hi, lo[::-1]])
    return concatenate([side, caps])


def torus(major: float = 1.0, minor: float = 0.3, n_major: int = 32, n_minor: int = 14) -> Mesh:
    """A torus around the z axis: ring radius ``major``, tube radius ``minor``."""
    u = np.arange(n_major) * (2.0 * np.pi / n_major)
    v = np.arange(n_minor) * (2.0 * np.pi / n_minor)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    normal = np.stack([np.cos(vv) * np.cos(uu), np.cos(vv) * np.sin(uu), np.sin(vv)], -1).reshape(-1, 3)
    centre = np.stack([np.cos(uu), np.sin(uu), np.zeros_like(uu)], -1).reshape(-1, 3) * major
    # With u along the ring and v around the tube, grid cells wind inwards: reverse them.
    triangles = _grid_triangles(n_major, n_minor, wrap_cols=True, wrap_rows=True)[:, ::-1]
    return Mesh(centre + minor * normal, normal, np.ascontiguousarray(triangles))


def heightfield(size_x: float, size_y: float, n: int, height: np.ndarray) -> Mesh:
    """An open terrain patch centred at the origin.

    Args:
        size_x, size_y: extent in x and y.
        n: vertices per side.
        height: (n, n) z values, row index along y, column along x.
    """
    check_shape(height, f"{n} {n}", "height")
    x = np.linspace(-0.5 * size_x, 0.5 * size_x, n)
    y = np.linspace(-0.5 * size_y, 0.5 * size_y, n)
    xx, yy = np.meshgrid(x, y, indexing="xy")
    vertices = np.stack([xx, yy, height], -1).reshape(-1, 3)
    triangles = _grid_triangles(n, n, wrap_cols=False)
    return with_vertex_normals(Mesh(vertices, np.zeros_like(vertices), triangles, closed=False))


def with_vertex_normals(mesh: Mesh) -> Mesh:
    """The mesh with area-weighted smooth vertex normals recomputed from its triangles."""
    v, t = mesh.vertices, mesh.triangles
    face_n = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])  # length = 2 * area
    normals = np.zeros_like(v)
    for corner in range(3):
        for axis in range(3):
            normals[:, axis] += np.bincount(t[:, corner], weights=face_n[:, axis], minlength=len(v))
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.where(length > 0, normals / np.maximum(length, 1e-30), mesh.normals)
    return Mesh(v, normals, t, mesh.closed)


def displaced(mesh: Mesh, amplitude: float, frequency: float, seed: int, octaves: int = 3) -> Mesh:
    """A noisy version of a smooth mesh: vertices pushed along their normals by fractal noise.

    Args:
        amplitude: largest displacement, in the mesh's units.
        frequency: lattice cells of the first noise octave per mesh unit.
    """
    require(amplitude >= 0 and frequency > 0, ConfigError, f"displaced: amplitude {amplitude} / frequency {frequency}")
    offset = (fbm(mesh.vertices * frequency, seed, octaves=octaves, gain=0.5) - 0.5) * (2.0 * amplitude / 0.5)
    vertices = mesh.vertices + mesh.normals * offset[:, None]
    return with_vertex_normals(Mesh(vertices, mesh.normals, mesh.triangles, mesh.closed))


def concatenate(meshes: Sequence[Mesh]) -> Mesh:
    """One mesh holding all of ``meshes``; closed only if all are."""
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return Mesh(
        np.concatenate([m.vertices for m in meshes]),
        np.concatenate([m.normals for m in meshes]),
        np.concatenate([m.triangles + o for m, o in zip(meshes, offsets, strict=True)]),
        all(m.closed for m in meshes),
    )


@dataclass(frozen=True)
class Geometry:
    """All meshes of a synthetic world, flattened for ray casting.

    Attributes:
        vertices: (N, 3) float32 world positions.
        normals: (N, 3) float32 unit vertex normals.
        triangles: (M, 3) uint32 vertex indices.
        material: (M,) int32 material index of each triangle.
        instance: (M,) int32 index of the object each triangle belongs to.
        closed: (I,) bool per object: True for solids (no camera may be inside).
    """

    vertices: np.ndarray
    normals: np.ndarray
    triangles: np.ndarray
    material: np.ndarray
    instance: np.ndarray
    closed: np.ndarray

    def raycasting_scene(self, backend: str | None = None) -> RayScene:
        """A ray-casting scene of every triangle (primitive id = row; :func:`mvs.synth.raycast.ray_scene`)."""
        return ray_scene(self.vertices, self.triangles, backend)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(3,) minimum and (3,) maximum corner of all vertices."""
        return self.vertices.min(axis=0), self.vertices.max(axis=0)


class GeometryBuilder:
    """Collects placed meshes with their materials; :meth:`finish` flattens them into a :class:`Geometry`."""

    def __init__(self) -> None:
        self._meshes: list[Mesh] = []
        self._materials: list[int] = []

    def add(self, mesh: Mesh, material: int, world_T_obj: np.ndarray | None = None) -> int:
        """Add one object; returns its instance index."""
        self._meshes.append(mesh if world_T_obj is None else mesh.transformed(world_T_obj))
        self._materials.append(int(material))
        return len(self._meshes) - 1

    def finish(self) -> Geometry:
        """Flatten every added mesh (at least one)."""
        require(bool(self._meshes), ConfigError, "GeometryBuilder.finish: no mesh was added")
        counts = [len(m.triangles) for m in self._meshes]
        merged = concatenate(self._meshes)
        return Geometry(
            vertices=merged.vertices.astype(np.float32),
            normals=merged.normals.astype(np.float32),
            triangles=merged.triangles.astype(np.uint32),
            material=np.repeat(np.asarray(self._materials, dtype=np.int32), counts),
            instance=np.repeat(np.arange(len(self._meshes), dtype=np.int32), counts),
            closed=np.asarray([m.closed for m in self._meshes], dtype=bool),
        )
