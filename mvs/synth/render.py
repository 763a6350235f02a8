"""Ray-cast rendering of a synthetic world: exact z-depth and a shaded linear-radiance image per view.

One primary ray per pixel centre (:mod:`mvs.synth.raycast`: Embree, or PyTorch) gives the ground-truth depth:
the ray directions have a camera-frame z component of 1, so ``t_hit`` times that component (1) is
the metric z-depth along the optical axis. Shading: procedural albedo at the hit point, Lambertian
diffuse from directional and point lights with ray-traced shadows, a hemisphere ambient term and an
optional Blinn-Phong highlight. Pixels on object boundaries and depth edges get four extra sub-pixel
rays (edge-adaptive anti-aliasing); the depth stays that of the pixel centre.

Convention: world z-up; pixel centres at integer coordinates (see :mod:`mvs.synth.cameras`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mvs.check import check_shape, check_shapes, require
from mvs.errors import ConfigError
from mvs.synth.cameras import camera_rays
from mvs.synth.noise import fbm
from mvs.synth.raycast import RayScene
from mvs.synth.shapes import Geometry
from mvs.synth.textures import Material, albedo

MISS = -1
# A pixel is on a depth edge when a 4-neighbour's depth differs by more than this fraction.
EDGE_DEPTH_JUMP = 0.03
# Sub-pixel offsets of the extra anti-aliasing rays, in pixels.
AA_OFFSETS = ((-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25))


@dataclass(frozen=True)
class Light:
    """A light of a world.

    Attributes:
        vector: (3,) world position of a point light, or unit direction towards a directional light.
        color: (3,) linear RGB irradiance at normal incidence (point lights: at zero distance).
        directional: True for a light at infinity (sun), False for a point light.
        falloff: point lights: irradiance = color / (1 + (distance / falloff)^2).
    """

    vector: np.ndarray
    color: np.ndarray
    directional: bool
    falloff: float = 1.0


@dataclass(frozen=True)
class LightRig:
    """The lights of a world as each view sees them (same lights, per-view changes of each).

    Attributes:
        vectors: (V, L, 3) per view: position (point light) or unit direction towards it.
        colors: (V, L, 3) per view linear irradiance.
        directional: (L,) bool.
        falloff: (L,) float.
    """

    vectors: np.ndarray
    colors: np.ndarray
    directional: np.ndarray
    falloff: np.ndarray

    @staticmethod
    def fixed(lights: Sequence[Light], views: int) -> LightRig:
        """The same lights for every view."""
        require(len(lights) > 0, ConfigError, "LightRig.fixed: a world needs at least one light")
        return LightRig(
            vectors=np.repeat(np.stack([lt.vector for lt in lights])[None], views, axis=0).astype(np.float64),
            colors=np.repeat(np.stack([lt.color for lt in lights])[None], views, axis=0).astype(np.float64),
            directional=np.array([lt.directional for lt in lights]),
            falloff=np.array([lt.falloff for lt in lights], dtype=np.float64),
        )


@dataclass(frozen=True)
class Sky:
    """What rays that hit nothing see (infinitely far, so the same from every view).

    Attributes:
        zenith: (3,) linear RGB straight up.
        horizon: (3,) linear RGB at the horizon.
        nadir: (3,) linear RGB below the horizon.
        clouds: cloud cover in [0, 1].
        seed: cloud noise seed.
    """

    zenith: np.ndarray
    horizon: np.ndarray
    nadir: np.ndarray
    clouds: float = 0.0
    seed: int = 0

    def radiance(self, dirs: np.ndarray) -> np.ndarray:
        """(N, 3) float32 radiance for (N, 3) unit world directions."""
        check_shape(dirs, "N 3", "dirs")
        e = dirs[:, 2:3]
        up = np.sqrt(np.clip(e, 0.0, 1.0))
        color = np.where(e >= 0, self.horizon + (self.zenith - self.horizon) * up,
                         self.horizon + (self.nadir - self.horizon) * np.clip(-4.0 * e, 0.0, 1.0))
        if self.clouds > 0:
            # A cloud layer at infinity: direction projected onto a plane above the camera.
            plane = dirs[:, :2] / np.maximum(e, 0.03) * 1.5
            q = np.concatenate([plane, np.zeros_like(e)], axis=1)
            density = fbm(q, self.seed, octaves=5, gain=0.55)
            cover = np.clip((density - (0.75 - 0.4 * self.clouds)) / 0.12, 0.0, 1.0) * (e[:, 0] > 0)
            white = self.horizon.max() * 1.3
            color = color + (white - color) * cover[:, None]
        return color.astype(np.float32)


@dataclass(frozen=True)
class World:
    """Everything needed to render: geometry, its materials, lights and the background.

    Attributes:
        geometry: the flattened meshes.
        materials: indexed by ``geometry.material``.
        lights: the lights (per-view changes come from a :class:`LightRig`).
        ambient_up: (3,) linear ambient irradiance on surfaces facing up.
        ambient_down: (3,) on surfaces facing down.
        sky: background of rays that hit nothing.
    """

    geometry: Geometry
    materials: tuple[Material, ...]
    lights: tuple[Light, ...]
    ambient_up: np.ndarray
    ambient_down: np.ndarray
    sky: Sky


@dataclass(frozen=True)
class Primary:
    """Primary-ray results of V views of size H x W.

    Attributes:
        depth: (V, H, W) float32 metric z-depth, 0 where the ray hits nothing.
        instance: (V, H, W) int32 object index of the hit, -1 (MISS) where nothing is hit.
        backfacing: (V,) float share of each view's pixels that see the inside of a closed object
            (a camera inside a solid sees only that).
        K: (V, 3, 3) intrinsics.
        cam_T_world: (V, 4, 4) world -> camera.
        trace: the raw hits, flat over V * H * W rays in (view, row, column) order, kept for shading:
            origins / dirs (R, 3), t (R,), prim (R,) int64 (-1 on a miss), uv (R, 2) barycentrics,
            ng (R, 3) geometric normals, view (R,) int view index.
    """

    depth: np.ndarray
    instance: np.ndarray
    backfacing: np.ndarray
    K: np.ndarray
    cam_T_world: np.ndarray
    trace: dict[str, np.ndarray]


def _trace(scene: RayScene, origins: np.ndarray, dirs: np.ndarray) -> dict[str, np.ndarray]:
    """Cast (N,) rays; returns flat arrays: t (N,) (inf on miss), prim (N,) int64 (-1), uv (N, 2), ng (N, 3)."""
    out = scene.cast(np.concatenate([origins, dirs], axis=1).astype(np.float32))
    out["prim"][~np.isfinite(out["t"])] = MISS
    return {"origins": origins, "dirs": dirs, **out}


class Renderer:
    """Renders one world from many cameras (the ray-casting scene is built once)."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.scene = world.geometry.raycasting_scene()

    def primary(self, K: np.ndarray, cam_T_world: np.ndarray, size: tuple[int, int]) -> Primary:
        """Cast one ray through every pixel centre of every view.

        Args:
            K: (V, 3, 3) intrinsics.
            cam_T_world: (V, 4, 4) world -> camera.
            size: (W, H) in pixels.
        """
        V = check_shapes([(K, "V 3 3", "K"), (cam_T_world, "V 4 4", "cam_T_world")])["V"]
        W, H = size
        view, v, u = (a.ravel() for a in np.meshgrid(np.arange(V), np.arange(H, dtype=np.float64),
                                                     np.arange(W, dtype=np.float64), indexing="ij"))
        trace = _trace(self.scene, *camera_rays(K, cam_T_world, view, u, v))
        trace["view"] = view
        hit = trace["prim"] >= 0
        # z-depth = t_hit times the camera-frame z component of the ray direction (1 by construction).
        dir_z = np.einsum("ni,ni->n", cam_T_world[view, 2, :3], trace["dirs"])
        depth = np.where(hit, trace["t"] * dir_z, 0.0).astype(np.float32).reshape(V, H, W)
        geo = self.world.geometry
        instance = np.where(hit, geo.instance[np.maximum(trace["prim"], 0)], MISS).astype(np.int32)
        inside = hit & (np.sum(trace["ng"] * trace["dirs"], axis=1) > 0)
        inside &= geo.closed[np.maximum(instance, 0)]
        backfacing = inside.reshape(V, H * W).mean(axis=1)
        return Primary(depth, instance.reshape(V, H, W), backfacing, K.copy(), cam_T_world.copy(), trace)

    def shade(self, primary: Primary, lights: LightRig) -> np.ndarray:
        """Linear radiance of every pixel, anti-aliased on edges.

        Returns:
            (V, H, W, 3) float32 linear RGB (not clipped; exposure comes later).
        """
        V, H, W = primary.depth.shape
        require(lights.vectors.shape[0] == V, ConfigError,
                f"shade: light rig has {lights.vectors.shape[0]} views, the cameras {V}")
        focal = 0.5 * (primary.K[:, 0, 0] + primary.K[:, 1, 1])
        radiance = self._shade(primary.trace, focal, lights).reshape(V, H, W, 3)
        edges = _edge_pixels(primary.depth, primary.instance)
        vi, yi, xi = np.nonzero(edges)
        if vi.size:
            total = radiance[vi, yi, xi].astype(np.float64)
            for du, dv in AA_OFFSETS:
                trace = _trace(self.scene, *camera_rays(primary.K, primary.cam_T_world, vi, xi + du, yi + dv))
                trace["view"] = vi
                total += self._shade(trace, focal, lights)
            radiance[vi, yi, xi] = (total / (1 + len(AA_OFFSETS))).astype(np.float32)
        return radiance

    def _shade(self, trace: dict[str, np.ndarray], focal: np.ndarray, lights: LightRig) -> np.ndarray:
        """(N, 3) float32 radiance of traced rays."""
        world, geo = self.world, self.world.geometry
        dirs, prim, view = trace["dirs"], trace["prim"], trace["view"]
        n_rays = len(prim)
        out = np.empty((n_rays, 3), dtype=np.float32)
        hit = prim >= 0
        unit = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
        if not np.all(hit):
            out[~hit] = world.sky.radiance(unit[~hit])
        if not np.any(hit):
            return out
        idx = np.nonzero(hit)[0]
        d, vd = unit[idx], view[idx]
        t = trace["t"][idx]
        p = trace["origins"][idx] + dirs[idx] * t[:, None]
        tri = geo.triangles[prim[idx]].astype(np.int64)
        bu, bv = trace["uv"][idx, 0:1], trace["uv"][idx, 1:2]
        vn = geo.normals
        ns = (1.0 - bu - bv) * vn[tri[:, 0]] + bu * vn[tri[:, 1]] + bv * vn[tri[:, 2]]
        ns /= np.maximum(np.linalg.norm(ns, axis=1, keepdims=True), 1e-12)
        ng = trace["ng"][idx]
        facing = np.where(np.sum(ng * d, axis=1, keepdims=True) > 0, -1.0, 1.0)
        ng, ns = ng * facing, ns * facing
        cos_view = np.abs(np.sum(ng * d, axis=1))
        footprint = t / focal[vd] / np.sqrt(np.maximum(cos_view, 0.05))
        mat_idx = geo.material[prim[idx]]
        base = np.empty((len(idx), 3), dtype=np.float32)
        spec_w = np.zeros(len(idx))
        shin = np.ones(len(idx))
        for m in np.unique(mat_idx):
            sel = mat_idx == m
            mat = world.materials[m]
            base[sel] = albedo(mat, p[sel], ns[sel], footprint[sel])
            spec_w[sel], shin[sel] = mat.specular, mat.shininess
        up = 0.5 + 0.5 * ns[:, 2:3]
        irradiance = world.ambient_down + (world.ambient_up - world.ambient_down) * up
        highlight = np.zeros((len(idx), 3))
        eps = 2e-4 * t * np.linalg.norm(dirs[idx], axis=1) + 1e-5 * (1.0 + np.abs(p).max(axis=1))
        lift = p + ng * eps[:, None]
        for li in range(lights.directional.shape[0]):
            vec, col = lights.vectors[vd, li], lights.colors[vd, li]
            if lights.directional[li]:
                ldir, energy, delta = vec, col, vec
            else:
                delta = vec - lift
                r = np.linalg.norm(delta, axis=1, keepdims=True)
                ldir = delta / np.maximum(r, 1e-12)
                energy = col / (1.0 + (r / lights.falloff[li]) ** 2)
            ndl = np.sum(ns * ldir, axis=1)
            lit = (ndl > 0) & (np.sum(ng * ldir, axis=1) > 0)
            cand = np.nonzero(lit)[0]
            if cand.size:
                rays = np.concatenate([lift[cand], delta[cand]], axis=1).astype(np.float32)
                tfar = np.inf if lights.directional[li] else 0.999
                lit[cand[self.scene.occluded(rays, tfar)]] = False
            gain = np.where(lit, ndl, 0.0)[:, None] * energy
            irradiance = irradiance + gain
            if np.any(spec_w > 0):
                half = ldir - d
                half /= np.maximum(np.linalg.norm(half, axis=1, keepdims=True), 1e-12)
                nh = np.clip(np.sum(ns * half, axis=1), 0.0, 1.0)
                highlight += np.where(lit, spec_w * nh**shin, 0.0)[:, None] * energy
        out[idx] = (base * irradiance + highlight).astype(np.float32)
        return out


def _edge_pixels(depth: np.ndarray, instance: np.ndarray) -> np.ndarray:
    """(V, H, W) bool: pixels whose right or lower neighbour shows another object or a depth jump."""
    check_shapes([(depth, "V H W", "depth"), (instance, "V H W", "instance")])
    edges = np.zeros(depth.shape, dtype=bool)
    for axis in (1, 2):
        a = [slice(None)] * 3
        b = [slice(None)] * 3
        a[axis], b[axis] = slice(None, -1), slice(1, None)
        da, db = depth[tuple(a)], depth[tuple(b)]
        jump = np.abs(da - db) > EDGE_DEPTH_JUMP * np.minimum(da, db)
        diff = (instance[tuple(a)] != instance[tuple(b)]) | jump
        edges[tuple(a)] |= diff
        edges[tuple(b)] |= diff
    return edges
