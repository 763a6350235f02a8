"""The three kinds of synthetic worlds and how cameras move through them.

- ``object``: DTU-like turntable. An object cluster (blobs, tori, boxes, cylinders, figurines) on a
  table, sometimes a backdrop; cameras on a ring or an arc, one or two rows, all looking at the
  cluster; depth range tight around it.
- ``indoor``: a room with floor, walls and ceiling, furniture along the walls (tables, cabinets,
  shelves, sofas, lamps, plants, pictures, rugs), ceiling lights; cameras inside walking, panning or
  orbiting a piece of furniture.
- ``outdoor``: a street with sidewalks, building facades on one or both sides, a second row of
  taller buildings, trees, poles, cars, terrain and far towers under a sunny sky; cameras moving
  forward along the street or sideways past the facades, at street level or from a drone.

Units are metres; world z is up. Every random choice comes from the ``rng`` passed in, so a layout
is a function of that generator's state.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from mvs.synth.cameras import look_at, random_intrinsics
from mvs.synth.noise import fbm
from mvs.synth.render import Light, Sky, World
from mvs.synth.shapes import (
    GeometryBuilder,
    Mesh,
    box,
    concatenate,
    cylinder,
    displaced,
    heightfield,
    pose,
    prism,
    quad,
    random_rotation,
    rotation,
    torus,
    uv_sphere,
)
from mvs.synth.textures import Material, random_material, srgb_to_linear

PoseSampler = Callable[[np.random.Generator, int, tuple[int, int]], tuple[np.ndarray, np.ndarray]]
"""(rng, views, (W, H)) -> K (V, 3, 3), cam_T_world (V, 4, 4)."""


@dataclass(frozen=True)
class Layout:
    """A world with its camera model.

    Attributes:
        world: what to render.
        sample_poses: draws a camera trajectory (may be called again if a draw is rejected).
        min_coverage: least share of pixels per view that must hit a surface.
        light_jitter_deg: how far directional lights may turn between views (0 = fixed lights).
    """

    world: World
    sample_poses: PoseSampler
    min_coverage: float
    light_jitter_deg: float


class _Scene:
    """Geometry and materials under construction."""

    def __init__(self) -> None:
        self.builder = GeometryBuilder()
        self.materials: list[Material] = []

    def material(self, mat: Material) -> int:
        self.materials.append(mat)
        return len(self.materials) - 1

    def add(self, mesh: Mesh, material: int, world_T_obj: np.ndarray | None = None) -> int:
        return self.builder.add(mesh, material, world_T_obj)


def _rest_on(mesh: Mesh, R: np.ndarray, x: float, y: float, z: float, scale: np.ndarray | float = 1.0) -> Mesh:
    """The mesh scaled (per axis), rotated by R and moved so that its lowest point sits at height z over (x, y)."""
    world_T_obj = pose(R) @ np.diag(np.append(np.broadcast_to(np.asarray(scale, dtype=np.float64), 3), 1.0))
    placed = mesh.transformed(world_T_obj)
    lo = placed.vertices.min(axis=0)
    hi = placed.vertices.max(axis=0)
    shift = np.array([x - 0.5 * (lo[0] + hi[0]), y - 0.5 * (lo[1] + hi[1]), z - lo[2]])
    return placed.transformed(pose(t=shift))


def _yaw(angle: float) -> np.ndarray:
    return rotation((0.0, 0.0, 1.0), angle)


def _loguniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def _gray(level: float) -> np.ndarray:
    return np.full(3, level, dtype=np.float64)


def _warm_white(rng: np.random.Generator, intensity: float) -> np.ndarray:
    tint = srgb_to_linear(np.array([1.0, rng.uniform(0.88, 1.0), rng.uniform(0.72, 1.0)]))
    return tint / tint.mean() * intensity


def _shared_or_per_view_k(rng: np.random.Generator, views: int, size: tuple[int, int], shared: float) -> np.ndarray:
    """(V, 3, 3): one camera for all views with probability ``shared``, else a zooming camera."""
    if rng.uniform() < shared:
        return np.repeat(random_intrinsics(rng, *size)[None], views, axis=0)
    return np.stack([random_intrinsics(rng, *size) for _ in range(views)])


def _object_shape(rng: np.random.Generator, radius: float) -> Mesh:
    """One random object of about ``radius``, in its own frame."""
    kind = rng.choice(["blob", "blob", "sphere", "torus", "box", "cylinder", "figurine", "knot"])
    if kind == "blob":
        base = uv_sphere(1.0, 20, 32)
        blob = displaced(base, rng.uniform(0.08, 0.3), rng.uniform(0.8, 2.5), int(rng.integers(2**31)))
        return blob.transformed(np.diag([*(radius * rng.uniform(0.6, 1.0, size=3)), 1.0]))
    if kind == "sphere":
        return uv_sphere(radius * rng.uniform(0.5, 1.0), 16, 24)
    if kind == "torus":
        major = radius * rng.uniform(0.6, 0.9)
        t = torus(major, major * rng.uniform(0.2, 0.45), 32, 14)
        return t.transformed(pose(rotation((1.0, 0.0, 0.0), rng.uniform(0, np.pi))))
    if kind == "box":
        return box(radius * rng.uniform(0.6, 1.8, size=3))
    if kind == "cylinder":
        return cylinder(radius * rng.uniform(0.3, 0.8), radius * rng.uniform(0.6, 2.0), 28)
    if kind == "knot":  # a wobbly torus: displaced, a noisy ring
        major = radius * rng.uniform(0.6, 0.9)
        t = displaced(torus(major, major * 0.3, 40, 16), major * 0.08, 2.0 / major, int(rng.integers(2**31)))
        return t.transformed(pose(random_rotation(rng)))
    # figurine: a base, a body and a head stacked on the z axis
    base_h = radius * rng.uniform(0.15, 0.35)
    base = cylinder(radius * rng.uniform(0.5, 0.8), base_h, 24).transformed(pose(t=(0, 0, 0.5 * base_h)))
    body_r = radius * rng.uniform(0.3, 0.5)
    body = displaced(uv_sphere(body_r, 16, 24), body_r * 0.15, 1.5 / body_r, int(rng.integers(2**31)))
    body = body.transformed(pose(t=(0, 0, base_h + body_r * 0.9)) @ np.diag([1.0, 1.0, rng.uniform(1.0, 1.6), 1.0]))
    head_r = body_r * rng.uniform(0.4, 0.7)
    top = body.vertices[:, 2].max()
    head = uv_sphere(head_r, 12, 18).transformed(pose(t=(0, 0, top + head_r * 0.8)))
    return concatenate([base, body, head])


def object_layout(rng: np.random.Generator) -> Layout:
    """A DTU-like turntable scene (see the module docstring)."""
    s = _Scene()
    r = rng.uniform(0.1, 0.35)  # radius of the object cluster, metres
    table_r = r * rng.uniform(1.8, 2.6)
    table_mat = s.material(random_material(
        rng, r * rng.uniform(0.1, 0.6), rng.choice(["fbm", "uniform", "stripes", "checker", "marble", "tiles"])))
    if rng.uniform() < 0.5:
        table = cylinder(table_r, 0.1 * r, 48)
    else:
        table = box((2 * table_r, 2 * table_r, 0.1 * r))
    s.add(table, table_mat, pose(_yaw(rng.uniform(0, np.pi)), t=(0, 0, -0.05 * r)))
    heights = []
    main: Mesh | None = None
    count = int(rng.integers(3, 8))
    for i in range(count):
        size = r * (rng.uniform(0.45, 0.7) if i == 0 else rng.uniform(0.15, 0.45))
        mesh = _object_shape(rng, size)
        R = _yaw(rng.uniform(0, 2 * np.pi)) if rng.uniform() < 0.7 else random_rotation(rng)
        stack = main is not None and rng.uniform() < 0.15
        if i == 0:
            x, y, z = rng.normal(0, 0.05 * r, 2).tolist() + [0.0]
        elif stack:
            # On top of the main object: rest on its highest vertices near the chosen spot, sunk a little.
            x, y = rng.normal(0, 0.1 * r, 2)
            near = np.linalg.norm(main.vertices[:, :2] - [x, y], axis=1) < 0.5 * size
            if not np.any(near):
                near = np.ones(len(main.vertices), dtype=bool)
            z = float(main.vertices[near, 2].max()) - 0.15 * size
        else:
            rho, phi = r * rng.uniform(0.35, 1.0), rng.uniform(0, 2 * np.pi)
            x, y, z = rho * np.cos(phi), rho * np.sin(phi), -0.02 * size
        placed = _rest_on(mesh, R, x, y, z)
        main = placed if i == 0 else main
        heights.append(float(placed.vertices[:, 2].max()))
        s.add(placed, s.material(random_material(rng, size * _loguniform(rng, 0.08, 1.5))))
    ring = rng.uniform() < 0.35
    span = 2 * np.pi if ring else np.radians(rng.uniform(60, 200))
    az0 = rng.uniform(0, 2 * np.pi)
    if not ring and rng.uniform() < 0.7:
        back = az0 + 0.5 * span + np.pi  # behind the object, seen from the middle of the arc
        dist = r * rng.uniform(1.4, 2.2)
        height = r * rng.uniform(2.5, 4.0)
        panel = box((0.04 * r, 4.5 * r, height))
        backdrop = s.material(random_material(rng, r * rng.uniform(0.2, 1.0), rng.choice(["uniform", "fbm"])))
        s.add(panel, backdrop, pose(_yaw(back), t=(dist * np.cos(back), dist * np.sin(back), 0.5 * height - 0.1 * r)))
    elevation = np.radians(rng.uniform(40, 65))
    key_dir = np.array([np.cos(az0 + rng.uniform(-1, 1)) * np.cos(elevation),
                        np.sin(az0 + rng.uniform(-1, 1)) * np.cos(elevation), np.sin(elevation)])
    lights = [Light(key_dir, _warm_white(rng, rng.uniform(1.8, 3.2)), directional=True)]
    if rng.uniform() < 0.5:
        fill = np.array([-key_dir[0], -key_dir[1], rng.uniform(0.3, 1.0)])
        lights.append(Light(fill / np.linalg.norm(fill), _warm_white(rng, rng.uniform(0.3, 0.9)), directional=True))
    ambient = rng.uniform(0.15, 0.45)
    background = rng.choice([0.002, 0.01, rng.uniform(0.02, 0.3)])
    world = World(
        geometry=s.builder.finish(),
        materials=tuple(s.materials),
        lights=tuple(lights),
        ambient_up=_gray(ambient),
        ambient_down=_gray(ambient * 0.5),
        sky=Sky(_gray(background), _gray(background * 1.2), _gray(background * 0.8)),
    )
    target_z = float(np.median(heights)) * rng.uniform(0.3, 0.6)
    base_elev = np.radians(rng.uniform(20, 50))
    rows = np.radians(rng.uniform(5, 12)) if rng.uniform() < 0.4 else 0.0
    base_dist = r * rng.uniform(2.6, 4.0)

    def sample_poses(prng: np.random.Generator, views: int, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        K = _shared_or_per_view_k(prng, views, size, shared=0.8)
        step = span / views if ring else span / max(views - 1, 1)
        poses = []
        for i in range(views):
            az = az0 + i * step + prng.normal(0, 0.08 * step)
            el = base_elev + (rows if i % 2 else -rows) + prng.normal(0, np.radians(2))
            d = base_dist * prng.uniform(0.93, 1.07)
            eye = np.array([d * np.cos(el) * np.cos(az), d * np.cos(el) * np.sin(az), target_z + d * np.sin(el)])
            target = np.array([*prng.normal(0, 0.08 * r, 2), target_z + prng.normal(0, 0.05 * r)])
            poses.append(look_at(eye, target, roll=prng.normal(0, np.radians(2))))
        return K, np.stack(poses)

    return Layout(world, sample_poses, min_coverage=0.25, light_jitter_deg=float(rng.choice([0.0, 6.0])))


def _room_faces(lx: float, ly: float, lz: float) -> list[tuple[str, Mesh]]:
    """Inward-facing floor, ceiling and four walls of a room centred at the origin on z = 0.

    Each face overlaps its neighbours by a centimetre so no ray slips through a corner.
    """
    pad = 0.02
    floor = quad(lx + pad, ly + pad)
    ceiling = quad(lx + pad, ly + pad).transformed(pose(rotation((1, 0, 0), np.pi), t=(0, 0, lz)))
    faces = [("floor", floor), ("ceiling", ceiling)]
    for name, angle, half in (("wall_x", 0.0, 0.5 * lx), ("wall_y", 0.5 * np.pi, 0.5 * ly),
                              ("wall_x", np.pi, 0.5 * lx), ("wall_y", 1.5 * np.pi, 0.5 * ly)):
        width = ly if name == "wall_x" else lx
        wall = quad(lz + pad, width + pad)  # x = height, y = along the wall, normal +z
        to_wall = pose(_yaw(angle)) @ pose(t=(half, 0, 0.5 * lz)) @ pose(rotation((0, 1, 0), -0.5 * np.pi))
        faces.append((name, wall.transformed(to_wall)))
    return faces


def _furniture(rng: np.random.Generator, kind: str) -> list[tuple[Mesh, str]]:
    """Parts of one piece of furniture in its own frame (back against y = 0, front towards -y, floor z = 0),
    each with a material role ('body', 'top', 'accent', 'decor')."""
    if kind == "table":
        w, d, h = rng.uniform(0.8, 1.8), rng.uniform(0.5, 0.9), rng.uniform(0.65, 0.8)
        top = box((w, d, 0.04)).transformed(pose(t=(0, -0.5 * d, h - 0.02)))
        legs = [box((0.05, 0.05, h - 0.04)).transformed(pose(t=(sx * (0.5 * w - 0.05), -0.5 * d + sy * (0.5 * d - 0.05),
                                                                   0.5 * (h - 0.04))))
                for sx in (-1, 1) for sy in (-1, 1)]
        parts = [(top, "top"), (concatenate(legs), "body")]
        for _ in range(int(rng.integers(0, 4))):
            size = rng.uniform(0.05, 0.15)
            decor = _object_shape(rng, size)
            parts.append((_rest_on(decor, _yaw(rng.uniform(0, 6.3)), rng.uniform(-0.4, 0.4) * w,
                                   -0.5 * d + rng.uniform(-0.3, 0.3) * d, h), "decor"))
        return parts
    if kind == "cabinet":
        w, d, h = rng.uniform(0.5, 1.6), rng.uniform(0.35, 0.6), rng.uniform(0.5, 2.0)
        body = box((w, d, h)).transformed(pose(t=(0, -0.5 * d, 0.5 * h)))
        doors = box((w * 0.46, 0.02, h * 0.85)).transformed(pose(t=(-0.25 * w, -d - 0.01, 0.5 * h)))
        doors2 = box((w * 0.46, 0.02, h * 0.85)).transformed(pose(t=(0.25 * w, -d - 0.01, 0.5 * h)))
        return [(body, "body"), (concatenate([doors, doors2]), "accent")]
    if kind == "shelf":
        w, d, h = rng.uniform(0.6, 1.5), rng.uniform(0.25, 0.45), rng.uniform(1.0, 2.2)
        boards = int(rng.integers(3, 6))
        parts = [box((0.03, d, h)).transformed(pose(t=(sx * 0.5 * w, -0.5 * d, 0.5 * h))) for sx in (-1, 1)]
        parts += [box((w, d, 0.025)).transformed(pose(t=(0, -0.5 * d, z)))
                  for z in np.linspace(0.05, h - 0.02, boards)]
        out = [(concatenate(parts), "body")]
        for z in np.linspace(0.05, h - 0.02, boards)[:-1]:
            for _ in range(int(rng.integers(0, 4))):  # books and boxes
                bw, bh = rng.uniform(0.05, 0.3), rng.uniform(0.1, 0.3)
                item = box((bw, d * rng.uniform(0.5, 0.9), bh))
                out.append((_rest_on(item, np.eye(3), rng.uniform(-0.4, 0.4) * w, -0.5 * d, z + 0.0125), "decor"))
        return out
    if kind == "sofa":
        w, d = rng.uniform(1.4, 2.4), rng.uniform(0.8, 1.0)
        seat = box((w, d, 0.42)).transformed(pose(t=(0, -0.5 * d, 0.21)))
        back = box((w, 0.2, 0.45)).transformed(pose(t=(0, -0.1, 0.64)))
        arms = [box((0.18, d, 0.22)).transformed(pose(t=(sx * (0.5 * w - 0.09), -0.5 * d, 0.53))) for sx in (-1, 1)]
        pillows = [displaced(uv_sphere(0.2, 10, 16), 0.03, 5.0, int(rng.integers(2**31))).transformed(
            pose(t=(px, -0.35, 0.6)) @ np.diag([1.0, 0.5, 0.8, 1.0])) for px in rng.uniform(-0.4, 0.4, 2) * w]
        return [(concatenate([seat, back, *arms]), "body"), (concatenate(pillows), "accent")]
    if kind == "lamp":
        h = rng.uniform(1.2, 1.7)
        foot = cylinder(0.15, 0.03, 20).transformed(pose(t=(0, -0.3, 0.015)))
        pole = cylinder(0.015, h, 10).transformed(pose(t=(0, -0.3, 0.5 * h)))
        shade = cylinder(rng.uniform(0.15, 0.25), 0.25, 24).transformed(pose(t=(0, -0.3, h)))
        return [(concatenate([foot, pole]), "body"), (shade, "accent")]
    if kind == "plant":
        pot_r = rng.uniform(0.12, 0.25)
        pot = cylinder(pot_r, pot_r * 1.5, 20).transformed(pose(t=(0, -pot_r - 0.05, 0.75 * pot_r)))
        leaves = displaced(uv_sphere(1.0, 16, 24), 0.3, 2.5, int(rng.integers(2**31)))
        leaves = leaves.transformed(pose(t=(0, -pot_r - 0.05, 1.5 * pot_r + 0.35)) @ np.diag([0.4, 0.4, 0.5, 1.0]))
        return [(pot, "body"), (leaves, "plant")]
    if kind == "picture":
        w, h = rng.uniform(0.3, 1.2), rng.uniform(0.3, 0.9)
        frame = box((w, 0.03, h)).transformed(pose(t=(0, -0.015, rng.uniform(1.2, 1.8))))
        return [(frame, "art")]
    # rug: a thin slab in front of the wall band
    w, d = rng.uniform(1.0, 2.5), rng.uniform(0.8, 1.6)
    return [(box((w, d, 0.01)).transformed(pose(t=(0, -0.5 * d - 0.3, 0.005))), "art")]


def indoor_layout(rng: np.random.Generator) -> Layout:
    """A furnished room with cameras inside (see the module docstring)."""
    s = _Scene()
    lx, ly, lz = rng.uniform(4.0, 8.0), rng.uniform(3.0, 6.0), rng.uniform(2.4, 3.2)
    floor_pattern = rng.choice(["tiles", "fbm", "stripes", "uniform", "checker", "marble"])
    floor_mat = s.material(random_material(rng, rng.uniform(0.25, 0.7), floor_pattern, max_saturation=0.5))
    wall_mats = {}
    for name, choices in (("wall_x", ["uniform", "uniform", "fbm", "bricks", "stripes"]),
                          ("wall_y", ["uniform", "fbm", "bricks", "stripes"])):
        pattern = rng.choice(choices)
        scale = rng.uniform(0.2, 0.35) if pattern == "bricks" else rng.uniform(0.1, 1.5)
        wall_mats[name] = s.material(random_material(rng, scale, pattern, max_saturation=0.4))
    ceiling_mat = s.material(random_material(rng, rng.uniform(0.5, 2.0), "uniform", max_saturation=0.15))
    for name, face in _room_faces(lx, ly, lz):
        mat = floor_mat if name == "floor" else ceiling_mat if name == "ceiling" else wall_mats[name]
        s.add(face, mat)
    wood = random_material(rng, rng.uniform(0.05, 0.3), rng.choice(["stripes", "marble", "fbm"]),
                           hue=rng.uniform(0.04, 0.12), max_saturation=0.6)
    body_mat = s.material(wood)
    taken: list[tuple[float, float, float, float]] = []  # (x0, y0, x1, y1) footprints along the walls
    focus_points = []  # centres of the furniture, where cameras like to look
    count = int(rng.integers(8, 16))
    kinds = ["table", "cabinet", "shelf", "sofa", "lamp", "plant", "picture", "rug"]
    for _ in range(count):
        kind = str(rng.choice(kinds, p=[0.2, 0.18, 0.14, 0.1, 0.1, 0.1, 0.12, 0.06]))
        parts = _furniture(rng, kind)
        wall = int(rng.integers(4))  # +x, +y, -x, -y; the piece's front (its -y) faces the room centre
        length_half = 0.5 * (ly if wall % 2 == 0 else lx)
        along = rng.uniform(-0.85, 0.85) * max(length_half - 0.5, 0.1)
        offset = [(0.5 * lx, along), (along, 0.5 * ly), (-0.5 * lx, along), (along, -0.5 * ly)][wall]
        angle = [1.5 * np.pi, 0.0, 0.5 * np.pi, np.pi][wall]
        world_T_obj = pose(_yaw(angle), t=(offset[0], offset[1], 0.0))
        placed = [(m.transformed(world_T_obj), role) for m, role in parts]
        allv = np.concatenate([m.vertices for m, _ in placed])
        foot = (allv[:, 0].min(), allv[:, 1].min(), allv[:, 0].max(), allv[:, 1].max())
        if kind not in ("picture", "rug") and any(
                foot[0] < t[2] and t[0] < foot[2] and foot[1] < t[3] and t[1] < foot[3] for t in taken):
            continue
        if kind not in ("picture", "rug"):
            taken.append(foot)
        focus_points.append(0.5 * (allv.min(axis=0) + allv.max(axis=0)))
        accent = s.material(random_material(rng, rng.uniform(0.03, 0.4)))
        for mesh, role in placed:
            if role == "body":
                mat = body_mat if rng.uniform() < 0.5 else s.material(random_material(rng, rng.uniform(0.05, 0.5)))
            elif role == "plant":
                mat = s.material(random_material(rng, rng.uniform(0.03, 0.15), rng.choice(["spots", "fbm"]),
                                                 hue=rng.uniform(0.2, 0.4)))
            elif role == "art":
                mat = s.material(random_material(rng, rng.uniform(0.03, 0.3), rng.choice(["fbm", "spots", "marble",
                                                                                          "checker", "stripes"])))
            elif role == "decor":
                mat = s.material(random_material(rng, rng.uniform(0.01, 0.1)))
            else:
                mat = accent
            s.add(mesh, mat)
    margin = 1.2
    free_x, free_y = max(0.5 * lx - margin, 0.3), max(0.5 * ly - margin, 0.3)
    for _ in range(int(rng.integers(2, 8))):  # clutter on the floor, between the walls and the free middle
        size = rng.uniform(0.08, 0.3)
        band = rng.uniform(0.35, margin - 0.2)
        wall = int(rng.integers(4))
        along_x, along_y = rng.uniform(-0.5, 0.5) * (lx - 1.0), rng.uniform(-0.5, 0.5) * (ly - 1.0)
        x, y = [(0.5 * lx - band, along_y), (along_x, 0.5 * ly - band), (band - 0.5 * lx, along_y),
                (along_x, band - 0.5 * ly)][wall]
        if any(t[0] - size < x < t[2] + size and t[1] - size < y < t[3] + size for t in taken):
            continue
        taken.append((x - size, y - size, x + size, y + size))
        item = _rest_on(_object_shape(rng, size), _yaw(rng.uniform(0, 2 * np.pi)), x, y, 0.0)
        focus_points.append(0.5 * (item.vertices.min(axis=0) + item.vertices.max(axis=0)))
        s.add(item, s.material(random_material(rng, size * _loguniform(rng, 0.1, 1.5))))
    if not focus_points:
        focus_points.append(np.array([0.5 * lx, 0.0, 1.0]))
    lights = []
    for _ in range(int(rng.integers(1, 3))):
        position = np.array([rng.uniform(-free_x, free_x), rng.uniform(-free_y, free_y), lz - rng.uniform(0.2, 0.4)])
        lights.append(Light(position, _warm_white(rng, rng.uniform(2.5, 6.0)), directional=False,
                            falloff=rng.uniform(1.5, 3.0)))
    ambient = rng.uniform(0.08, 0.25)
    world = World(
        geometry=s.builder.finish(),
        materials=tuple(s.materials),
        lights=tuple(lights),
        ambient_up=_gray(ambient),
        ambient_down=_gray(ambient * 0.7),
        sky=Sky(_gray(0.0), _gray(0.0), _gray(0.0)),
    )
    motion = rng.choice(["walk", "pan", "orbit"])

    def sample_poses(prng: np.random.Generator, views: int, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        K = _shared_or_per_view_k(prng, views, size, shared=0.9)
        start = np.array([prng.uniform(-free_x, free_x), prng.uniform(-free_y, free_y), prng.uniform(1.1, 1.8)])
        focus = focus_points[int(prng.integers(len(focus_points)))]
        to_focus = focus - start
        yaw0 = np.arctan2(to_focus[1], to_focus[0]) + np.radians(prng.uniform(-20, 20))
        pitch = np.arctan2(to_focus[2], np.linalg.norm(to_focus[:2])) + np.radians(prng.uniform(-8, 8))
        heading = prng.uniform(0, 2 * np.pi)
        step = prng.uniform(0.1, 0.35)
        turn = np.radians(prng.uniform(4, 12)) * prng.choice([-1.0, 1.0])
        radius = max(np.linalg.norm(start[:2] - focus[:2]), 1.0)
        az_start = np.arctan2(start[1] - focus[1], start[0] - focus[0])
        poses = []
        for i in range(views):
            if motion == "walk":
                eye = start + i * step * np.array([np.cos(heading), np.sin(heading), 0.0])
                yaw = yaw0 + prng.normal(0, np.radians(4))
            elif motion == "pan":
                eye = start + prng.normal(0, 0.05, 3) * [1, 1, 0.3]
                yaw = yaw0 + i * turn
            else:
                az = az_start + i * turn
                eye = np.array([focus[0] + radius * np.cos(az), focus[1] + radius * np.sin(az), start[2]])
                target = focus + prng.normal(0, 0.05, 3)
                yaw = np.arctan2(target[1] - eye[1], target[0] - eye[0])
                pitch = np.arctan2(target[2] - eye[2], np.linalg.norm(target[:2] - eye[:2]))
            eye = np.clip(eye, [-free_x, -free_y, 0.5], [free_x, free_y, lz - 0.5])
            p = pitch + prng.normal(0, np.radians(2))
            forward = np.array([np.cos(yaw) * np.cos(p), np.sin(yaw) * np.cos(p), np.sin(p)])
            poses.append(look_at(eye, eye + forward, roll=prng.normal(0, np.radians(2))))
        return K, np.stack(poses)

    return Layout(world, sample_poses, min_coverage=0.99, light_jitter_deg=0.0)


def _terrain(rng: np.random.Generator, extent: float, street_half: float) -> Mesh:
    """Ground: flat near the street, rolling hills further out."""
    n = 56
    x = np.linspace(-0.5 * extent, 0.5 * extent, n)
    xx, yy = np.meshgrid(x, x, indexing="xy")
    pts = np.stack([xx, yy, np.zeros_like(xx)], -1).reshape(-1, 3) / rng.uniform(40.0, 90.0)
    bumps = (fbm(pts, int(rng.integers(2**31)), octaves=4, gain=0.5).reshape(n, n) - 0.5) / 0.17
    away = np.clip((np.abs(yy) - street_half - 25.0) / 60.0, 0.0, 1.0)
    height = bumps * rng.uniform(1.0, 12.0) * away**2 - 0.02
    return heightfield(extent, extent, n, height)


def outdoor_layout(rng: np.random.Generator) -> Layout:
    """A street scene with a wide depth range (see the module docstring)."""
    s = _Scene()
    road_half = rng.uniform(3.5, 8.0)
    walk = rng.uniform(1.5, 4.0)
    street_half = road_half + walk
    extent = 420.0
    ground = s.material(random_material(rng, rng.uniform(1.0, 6.0), rng.choice(["fbm", "spots"]),
                                        hue=rng.uniform(0.12, 0.3), max_saturation=0.5))
    s.add(_terrain(rng, extent, street_half), ground)
    asphalt = random_material(rng, rng.uniform(0.3, 2.0), "fbm", max_saturation=0.08)
    asphalt = replace(asphalt, colors=asphalt.colors * 0.25 + 0.02, grain=0.1)
    length = 240.0
    s.add(box((length, 2 * road_half, 0.04)), s.material(asphalt), pose(t=(0, 0, 0.0)))
    paving = s.material(random_material(rng, rng.uniform(0.3, 0.8), rng.choice(["tiles", "bricks", "fbm"]),
                                        max_saturation=0.25))
    for side in (-1, 1):
        s.add(box((length, walk, 0.15)), paving, pose(t=(0, side * (road_half + 0.5 * walk), 0.075)))
    sides = [-1, 1] if rng.uniform() < 0.7 else [int(rng.choice([-1, 1]))]
    for side in sides:
        for row in (0, 1):
            x = -0.5 * length + rng.uniform(0, 10)
            while x < 0.5 * length - 6:
                w = rng.uniform(6, 20)
                d = rng.uniform(8, 16)
                h = rng.uniform(4, 30) * (1.0 + row * rng.uniform(0.5, 1.5))
                if rng.uniform() < 0.08:
                    h *= 2.0
                setback = rng.uniform(0.0, 3.0) + row * rng.uniform(20, 35)
                cy = side * (street_half + setback + 0.5 * d)
                facade_pattern = rng.choice(["windows", "windows", "bricks", "fbm"])
                facade = random_material(rng, rng.uniform(2.5, 4.0), facade_pattern, max_saturation=0.35)
                if facade.pattern == "bricks":
                    facade = replace(facade, scale=rng.uniform(0.2, 0.35))
                mat = s.material(facade)
                s.add(box((w, d, h)), mat, pose(t=(x + 0.5 * w, cy, 0.5 * h)))
                if h < 12 and rng.uniform() < 0.4:
                    roof = s.material(random_material(rng, rng.uniform(0.2, 0.6), rng.choice(["tiles", "stripes"]),
                                                      max_saturation=0.45))
                    s.add(prism(w, d, rng.uniform(2, 5)), roof, pose(t=(x + 0.5 * w, cy, h)))
                elif row == 0 and rng.uniform() < 0.5:
                    floors = np.arange(3.0, h - 1.0, rng.uniform(3.0, 4.0))
                    for z in floors[rng.uniform(size=len(floors)) < 0.5]:
                        depth_out = rng.uniform(0.6, 1.4)
                        slab = box((w * rng.uniform(0.3, 0.9), depth_out, 0.2))
                        s.add(slab, mat, pose(t=(x + 0.5 * w, side * (street_half + setback - 0.5 * depth_out), z)))
                x += w + rng.uniform(0.0, 6.0)
    foliage = s.material(random_material(rng, rng.uniform(0.2, 0.8), rng.choice(["spots", "fbm"]),
                                         hue=rng.uniform(0.18, 0.38)))
    bark = s.material(random_material(rng, rng.uniform(0.05, 0.3), "fbm", hue=0.08))
    if rng.uniform() < 0.7:
        spacing = rng.uniform(8, 16)
        for side in sides:
            for x in np.arange(-0.5 * length + 5, 0.5 * length - 5, spacing) + rng.uniform(0, spacing):
                y = side * (road_half + rng.uniform(0.4, 0.8) * walk)
                trunk_h = rng.uniform(2.0, 4.0)
                s.add(cylinder(rng.uniform(0.12, 0.3), trunk_h, 12), bark, pose(t=(x, y, 0.5 * trunk_h)))
                crown = rng.uniform(1.2, 3.0)
                leaves = displaced(uv_sphere(1.0, 12, 18), 0.25, 2.0, int(rng.integers(2**31)))
                s.add(leaves, foliage, pose(t=(x, y, trunk_h + 0.7 * crown)) @ np.diag([crown, crown, 1.2 * crown, 1]))
    metal = s.material(random_material(rng, 0.5, "uniform"))
    for x in np.arange(-0.5 * length, 0.5 * length, rng.uniform(15, 30)):
        side = sides[int(rng.integers(len(sides)))]
        s.add(cylinder(0.08, 5.0, 8), metal, pose(t=(x, side * (road_half + 0.3), 2.5)))
    for _ in range(int(rng.integers(0, 10))):
        car_w, car_l = rng.uniform(1.6, 1.9), rng.uniform(3.8, 4.8)
        paint = random_material(rng, 1.0, "uniform")
        paint = replace(paint, specular=rng.uniform(0.2, 0.5), shininess=rng.uniform(30, 90))
        mat = s.material(paint)
        x, side = rng.uniform(-0.45, 0.45) * length, rng.choice([-1, 1])
        y = side * (road_half - 0.5 * car_w - 0.3)
        body = box((car_l, car_w, 0.8)).transformed(pose(t=(0, 0, 0.65)))
        cabin = box((car_l * 0.55, car_w * 0.9, 0.6)).transformed(pose(t=(-0.1 * car_l, 0, 1.35)))
        s.add(concatenate([body, cabin]), mat, pose(t=(x, y, 0.0)))
    far = s.material(random_material(rng, rng.uniform(3.0, 6.0), rng.choice(["windows", "fbm"]), max_saturation=0.3))
    for _ in range(int(rng.integers(2, 8))):
        d, phi = rng.uniform(130, 190), rng.uniform(0, 2 * np.pi)
        size = rng.uniform(10, 30)
        h = rng.uniform(20, 80)
        where = (d * np.cos(phi), d * np.sin(phi), 0.5 * h)
        s.add(box((size, size, h)), far, pose(_yaw(rng.uniform(0, np.pi)), t=where))
    sun_el, sun_az = np.radians(rng.uniform(15, 70)), rng.uniform(0, 2 * np.pi)
    sun = np.array([np.cos(sun_el) * np.cos(sun_az), np.cos(sun_el) * np.sin(sun_az), np.sin(sun_el)])
    sky_level = rng.uniform(0.25, 0.6)
    zenith = srgb_to_linear(np.array([0.35, 0.55, 0.9])) * sky_level * 2.0
    horizon = srgb_to_linear(np.array([0.8, 0.85, 0.92])) * sky_level * 2.0
    world = World(
        geometry=s.builder.finish(),
        materials=tuple(s.materials),
        lights=(Light(sun, _warm_white(rng, rng.uniform(2.5, 4.5)), directional=True),),
        ambient_up=srgb_to_linear(np.array([0.6, 0.7, 0.85])) * sky_level,
        ambient_down=_gray(0.1 * sky_level),
        sky=Sky(zenith, horizon, _gray(0.05), clouds=rng.uniform(0.0, 0.8), seed=int(rng.integers(2**31))),
    )
    motion = rng.choice(["forward", "forward", "sideways"])
    drone = rng.uniform() < 0.25

    def sample_poses(prng: np.random.Generator, views: int, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        K = _shared_or_per_view_k(prng, views, size, shared=0.9)
        height = prng.uniform(6.0, 25.0) if drone else prng.uniform(1.4, 2.2)
        lateral = prng.uniform(-0.4, 0.4) * road_half
        direction = prng.choice([-1.0, 1.0])
        x0 = prng.uniform(-40, 40)
        if motion == "forward":
            step = prng.uniform(0.5, 2.0)
            yaw0 = (0.0 if direction > 0 else np.pi) + np.radians(prng.uniform(-25, 25))
        else:
            step = prng.uniform(0.5, 2.5)
            yaw0 = sides[int(prng.integers(len(sides)))] * 0.5 * np.pi + np.radians(prng.uniform(-30, 30))
        pitch0 = np.radians(prng.uniform(-35, -10) if drone else prng.uniform(-8, 10))
        poses = []
        for i in range(views):
            eye = np.array([x0 + direction * i * step, lateral + prng.normal(0, 0.05), height + prng.normal(0, 0.03)])
            yaw = yaw0 + prng.normal(0, np.radians(1.5))
            p = pitch0 + prng.normal(0, np.radians(1.0))
            forward = np.array([np.cos(yaw) * np.cos(p), np.sin(yaw) * np.cos(p), np.sin(p)])
            poses.append(look_at(eye, eye + forward, roll=prng.normal(0, np.radians(1.5))))
        return K, np.stack(poses)

    return Layout(world, sample_poses, min_coverage=0.3, light_jitter_deg=0.0)


LAYOUTS: dict[str, Callable[[np.random.Generator], Layout]] = {
    "object": object_layout,
    "indoor": indoor_layout,
    "outdoor": outdoor_layout,
}
