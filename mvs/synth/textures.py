"""Solid procedural materials: albedo as a function of the 3D surface point.

Patterns range from near-uniform (weak texture, the hard case for matching) through smooth and busy
fractal noise (photo-like), repetitive stripes, checkers, tiles and bricks (the ambiguous case) to
facade windows. Since a pattern is a function of the world position, every view sees the same
surface texture; each pattern is band limited by the pixel footprint (see :mod:`mvs.synth.noise`),
so detail below a pixel averages out the way it does in a camera.

Convention: colours are linear RGB albedo in [0, 1]; ``points`` are world coordinates, ``footprint``
the world size of a pixel on the surface at that point.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from mvs.check import check_shapes, require
from mvs.errors import ConfigError
from mvs.synth.noise import fbm, octave_weight, value_noise
from mvs.synth.shapes import random_rotation

if TYPE_CHECKING:
    from mvs.synth.photo_textures import PhotoTexture

PATTERNS = ("uniform", "fbm", "stripes", "checker", "marble", "spots", "tiles", "bricks", "windows")
"""The procedural patterns."""
MATERIAL_PATTERNS = (*PATTERNS, "photo")
"""Every pattern a :class:`Material` may have: "photo" (a crop of a real photograph,
:mod:`mvs.synth.photo_textures`) replaces materials only when a training run supplies photographs."""
FBM_STD = 0.17  # spread of mvs.synth.noise.fbm around 0.5


@dataclass(frozen=True)
class Material:
    """A procedural surface.

    Attributes:
        pattern: one of :data:`PATTERNS`.
        colors: (3, 3) linear RGB albedo: base, second and accent colour.
        scale: world size of the pattern's largest feature (noise cell, stripe period, tile).
        frame: (3, 3) rotation applied to world points before the pattern (texture orientation).
        offset: (3,) shift of the pattern in its own units.
        axis: (3,) unit direction of stripes and marble veins (in the texture frame).
        octaves: fractal octaves of the noise patterns.
        gain: fractal roughness, 0.3 (smooth) to 0.7 (busy).
        contrast: stretch of the noise around its mean (1 = as generated).
        fill: stripe duty offset, spot threshold shift or window fraction, pattern-dependent.
        warp: how much noise bends stripes and veins.
        aspect: tile / window height over width.
        dirt: amplitude of a large-scale multiplicative stain.
        grain: amplitude of a fine multiplicative grain.
        specular: Blinn-Phong weight (0 = Lambertian).
        shininess: Blinn-Phong exponent.
        seed: noise seed of this material.
        photo: the crop of a "photo" material (None for the procedural patterns).
    """

    pattern: str
    colors: np.ndarray
    scale: float
    frame: np.ndarray
    offset: np.ndarray
    axis: np.ndarray
    octaves: int = 4
    gain: float = 0.5
    contrast: float = 2.0
    fill: float = 0.5
    warp: float = 0.0
    aspect: float = 1.0
    dirt: float = 0.0
    grain: float = 0.0
    specular: float = 0.0
    shininess: float = 32.0
    seed: int = 0
    photo: PhotoTexture | None = None

    def __post_init__(self) -> None:
        require(self.pattern in MATERIAL_PATTERNS, ConfigError,
                f"Material.pattern {self.pattern!r} not in {MATERIAL_PATTERNS}")
        require((self.pattern == "photo") == (self.photo is not None), ConfigError,
                "Material.photo is required by the 'photo' pattern and only by it")
        require(self.scale > 0, ConfigError, f"Material.scale must be > 0, got {self.scale}")


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] (any shape) to linear intensity."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """Linear intensity in [0, 1] (any shape, float32 kept) to sRGB encoding."""
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * np.power(c, 1.0 / 2.4) - 0.055).astype(c.dtype)


def hsv_to_rgb(h: float, s: float, v: float) -> np.ndarray:
    """(3,) RGB of a hue in [0, 1) (wraps), saturation and value in [0, 1]."""
    k = (np.array([5.0, 3.0, 1.0]) + h * 6.0) % 6.0
    return v - v * s * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)


def _ramp(t: np.ndarray, colors: np.ndarray) -> np.ndarray:
    """(N, 3) piecewise-linear blend of the three colours at t = 0, 0.5, 1 for (N,) t."""
    t = np.clip(t, 0.0, 1.0)[:, None]
    lo = colors[0] + (colors[1] - colors[0]) * (2.0 * t)
    hi = colors[1] + (colors[2] - colors[1]) * (2.0 * t - 1.0)
    return np.where(t < 0.5, lo, hi)


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N, 3) a + (b - a) t for colours a, b ((3,) or (N, 3)) and (N,) t."""
    return a + (b - a) * t[:, None]


def _square(phase: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """A band-limited square wave in [-1, 1] of period 1 in ``phase``, edges one footprint wide."""
    sharp = np.clip(1.0 / (np.pi * np.maximum(footprint, 1e-9)), 1.0, 40.0)
    return np.clip(np.sin(2.0 * np.pi * phase) * sharp, -1.0, 1.0)


def _plane_coords(points: np.ndarray, normals: np.ndarray, vertical: bool) -> tuple[np.ndarray, np.ndarray]:
    """(N,) u, (N,) v: 2D coordinates on the plane of the dominant normal axis.

    With ``vertical``, v is always the world height z and u the horizontal axis across the face
    (for walls and facades); otherwise the two axes other than the dominant one.
    """
    a = np.abs(normals)
    if vertical:
        u = np.where(a[:, 0] >= a[:, 1], points[:, 1], points[:, 0])
        return u, points[:, 2]
    dom = np.argmax(a, axis=1)
    u = np.where(dom == 0, points[:, 1], points[:, 0])
    v = np.where(dom == 2, points[:, 1], points[:, 2])
    return u, v


def _tile_hash(iu: np.ndarray, iv: np.ndarray, seed: int) -> np.ndarray:
    """(N,) a random value in [0, 1) per integer tile (iu, iv) for (N,) integer-valued iu, iv."""
    # At integer coordinates value noise returns exactly the hashed value of that lattice node.
    return value_noise(np.stack([iu, iv, np.zeros_like(iu)], -1), seed)


def _tiles(mat: Material, x: np.ndarray, fp: np.ndarray, normals: np.ndarray, brick: bool) -> np.ndarray:
    u, v = _plane_coords(x, normals, vertical=brick)
    width, height = (1.0, 1.0 / (2.0 * mat.aspect)) if brick else (1.0, mat.aspect)
    row = np.floor(v / height)
    shift = np.where(row % 2 == 1, 0.5, 0.0) if brick else 0.0
    cu = u / width + shift
    fu, fv = cu - np.floor(cu), v / height - row
    # Distance to the nearest tile edge in pattern units, against the half width of the grout line.
    edge = np.minimum(np.minimum(fu, 1.0 - fu) * width, np.minimum(fv, 1.0 - fv) * height)
    grout_half = 0.5 * mat.fill * 0.15 * min(width, height)
    inside = np.clip((edge - grout_half) / np.maximum(fp, 1e-9) + 0.5, 0.0, 1.0)
    tone = _tile_hash(np.floor(cu), row, mat.seed)
    tile = _mix(mat.colors[0], mat.colors[1], tone)
    tile = tile * (1.0 + 0.25 * (fbm(x * 4.0, mat.seed + 3, 3, 0.5, fp * 4.0) - 0.5))[:, None]
    color = _mix(mat.colors[2], tile, inside)
    mean = 0.5 * (mat.colors[0] + mat.colors[1])
    return _mix(mean, color, octave_weight(min(width, height), fp))


def _windows(mat: Material, x: np.ndarray, fp: np.ndarray, normals: np.ndarray) -> np.ndarray:
    stain = fbm(x * 2.0, mat.seed, 4, 0.5, fp * 2.0) - 0.5
    plaster = _mix(mat.colors[0], mat.colors[1], np.clip(0.5 + stain, 0.0, 1.0) * 0.35)
    u, v = _plane_coords(x, normals, vertical=True)
    cv = v / mat.aspect
    fu, fv = u - np.floor(u), cv - np.floor(cv)
    half_w, half_h = 0.5 * mat.fill, 0.5 * (0.25 + 0.5 * mat.fill)
    du = half_w - np.abs(fu - 0.5)  # > 0 inside the window column
    dv = (half_h - np.abs(fv - 0.5)) * mat.aspect
    inside = np.clip(np.minimum(du, dv) / np.maximum(fp, 1e-9) + 0.5, 0.0, 1.0)
    inside *= np.abs(normals[:, 2]) < 0.7  # no windows on roofs and floors
    glass_tone = 0.5 + (fbm(x * 0.7 + 5.0, mat.seed + 1, 2, 0.5, fp * 0.7) - 0.5) * 2.0
    lit = _tile_hash(np.floor(u), np.floor(cv), mat.seed + 2) > 0.85  # a few lit or curtained panes
    glass = _mix(mat.colors[2] * 0.5, mat.colors[2], glass_tone)
    glass = np.where(lit[:, None], mat.colors[1], glass)
    color = _mix(plaster, glass, inside)
    mean = plaster + (mat.colors[2] * 0.75 - plaster) * (4.0 * half_w * half_h)
    return _mix(mean, color, octave_weight(min(1.0, mat.aspect), fp))


def albedo(mat: Material, points: np.ndarray, normals: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Evaluate a material at surface points.

    Args:
        mat: the material.
        points: (N, 3) world positions.
        normals: (N, 3) unit world normals (used by planar patterns: tiles, bricks, windows).
        footprint: (N,) world size of one pixel at each point.

    Returns:
        (N, 3) float32 linear albedo in [0, 0.95].
    """
    check_shapes([(points, "N 3", "points"), (normals, "N 3", "normals"), (footprint, "N", "footprint")])
    x = (points @ mat.frame.T) / mat.scale + mat.offset
    fp = footprint / mat.scale
    c = mat.colors
    p = mat.pattern
    if p == "uniform":
        color = c[0] * (1.0 + 0.15 * (fbm(x * 0.5, mat.seed, 2, 0.5, fp * 0.5) - 0.5))[:, None]
    elif p == "fbm":
        t = 0.5 + (fbm(x, mat.seed, mat.octaves, mat.gain, fp) - 0.5) * mat.contrast
        color = _ramp(t, c)
    elif p == "stripes":
        bend = mat.warp * (fbm(x * 0.5, mat.seed, 3, 0.5, fp * 0.5) - 0.5) / FBM_STD
        s = _square(x @ mat.axis + bend, fp) + (mat.fill - 0.5)
        color = _mix(c[0], c[1], 0.5 + 0.5 * np.clip(s, -1, 1) * octave_weight(1.0, fp))
    elif p == "checker":
        s = _square(0.5 * x[:, 0], 0.5 * fp) * _square(0.5 * x[:, 1], 0.5 * fp) * _square(0.5 * x[:, 2], 0.5 * fp)
        color = _mix(c[0], c[1], 0.5 + 0.5 * s * octave_weight(2.0, fp))
    elif p == "marble":
        turb = (fbm(x, mat.seed, mat.octaves, mat.gain, fp) - 0.5) / FBM_STD
        s = 0.5 + 0.5 * np.sin(2.0 * np.pi * (x @ mat.axis + 0.25 * mat.warp * turb))
        t = 0.5 + (s**mat.contrast - 0.5) * octave_weight(0.5, fp)
        color = _ramp(t, c)
    elif p == "spots":
        f = fbm(x, mat.seed, 3, 0.5, fp)
        threshold = 0.5 + 0.15 * (mat.fill - 0.5)
        t = np.clip((f - threshold) / 0.04 + 0.5, 0.0, 1.0)
        color = _mix(c[0], c[1], t)
    elif p in ("tiles", "bricks"):
        color = _tiles(mat, x, fp, normals, brick=p == "bricks")
    elif p == "photo":
        from mvs.synth.photo_textures import photo_albedo  # that module builds on this one

        color = photo_albedo(mat, x, normals, fp)
    else:
        color = _windows(mat, x, fp, normals)
    if mat.dirt > 0:
        stain = (fbm(x * 0.21 + 3.3, mat.seed + 101, 3, 0.5, fp * 0.21) - 0.5) / FBM_STD
        color = color * np.clip(1.0 + 0.5 * mat.dirt * stain, 0.2, 2.0)[:, None]
    if mat.grain > 0:
        fine = value_noise(x * 7.3 + 1.7, mat.seed + 202) - 0.5
        color = color * (1.0 + 2.0 * mat.grain * fine * octave_weight(1.0 / 7.3, fp))[:, None]
    return np.clip(color, 0.0, 0.95).astype(np.float32)


def random_palette(rng: np.random.Generator, hue: float | None = None, contrast: float = 0.5,
                   max_saturation: float = 0.85) -> np.ndarray:
    """(3, 3) linear RGB: a base colour, a second one ``contrast`` (0..1) away, and an accent.

    Saturations are mostly low (at most ``max_saturation``) and values mid-range, like real surfaces.
    """
    h0 = rng.uniform() if hue is None else hue
    s0 = float(np.clip(rng.beta(1.3, 3.2), 0.0, 0.85))
    v0 = rng.uniform(0.25, 0.9)
    spread = 0.12 if hue is None else 0.05  # a prescribed hue (foliage, wood) keeps the palette near it
    if hue is None and rng.uniform() < 0.15:
        h1 = h0 + 0.5 + rng.uniform(-0.1, 0.1)  # complementary
    else:
        h1 = h0 + rng.uniform(-spread, spread)
    v1 = float(np.clip(v0 * np.exp(rng.choice([-1.0, 1.0]) * contrast * rng.uniform(0.3, 1.6)), 0.03, 0.95))
    s1 = float(np.clip(s0 + rng.uniform(-0.3, 0.2), 0.0, 0.85))
    h2 = h0 + rng.uniform(-4 * spread, 4 * spread)
    v2 = rng.uniform(0.05, 0.95)
    s2 = float(np.clip(rng.beta(1.3, 2.5), 0.0, 0.8))
    s0, s1, s2 = (min(x, max_saturation) for x in (s0, s1, s2))
    srgb = np.stack([hsv_to_rgb(h0, s0, v0), hsv_to_rgb(h1, s1, v1), hsv_to_rgb(h2, s2, v2)])
    return srgb_to_linear(srgb)


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def random_material(
    rng: np.random.Generator,
    scale: float,
    pattern: str | None = None,
    hue: float | None = None,
    axis_aligned: bool | None = None,
    max_saturation: float = 0.85,
) -> Material:
    """A random material.

    Args:
        rng: random source (the material is a function of its state).
        scale: world size of the pattern's largest feature.
        pattern: one of :data:`PATTERNS`, or None to draw one (noise-like patterns are most common).
        hue: base hue in [0, 1), or None to draw one.
        axis_aligned: orient the pattern with the world axes (True), randomly (False) or draw (None).
        max_saturation: cap on the palette's saturation (muted surfaces: walls, facades, roads).
    """
    if pattern is None:
        weights = {"uniform": 0.12, "fbm": 0.34, "stripes": 0.1, "checker": 0.07, "marble": 0.12, "spots": 0.1,
                   "tiles": 0.07, "bricks": 0.05, "windows": 0.03}
        pattern = str(rng.choice(list(weights), p=np.asarray(list(weights.values())) / sum(weights.values())))
    require(pattern in PATTERNS, ConfigError, f"random_material: pattern {pattern!r} not in {PATTERNS}")
    if axis_aligned is None:
        axis_aligned = pattern in ("tiles", "bricks", "windows") or rng.uniform() < 0.5
    frame = np.eye(3) if axis_aligned else random_rotation(rng)
    axis = _unit(rng) if rng.uniform() < 0.6 else np.eye(3)[rng.integers(3)]
    busy = rng.uniform()
    glossy = rng.uniform() < 0.25
    return Material(
        pattern=pattern,
        colors=random_palette(rng, hue, contrast=0.2 + 0.8 * busy, max_saturation=max_saturation),
        scale=float(scale),
        frame=frame,
        offset=rng.uniform(0.0, 100.0, size=3),
        axis=axis,
        octaves=int(rng.integers(3, 7)),
        gain=0.3 + 0.4 * busy,
        contrast=rng.uniform(1.2, 3.0) if pattern != "marble" else rng.uniform(0.5, 4.0),
        fill=rng.uniform(0.2, 0.8),
        warp=rng.uniform(0.0, 0.6) if rng.uniform() < 0.5 else 0.0,
        aspect=rng.uniform(0.6, 1.6),
        dirt=rng.uniform(0.0, 0.5),
        grain=rng.uniform(0.0, 0.12),
        specular=rng.uniform(0.03, 0.3) if glossy else 0.0,
        shininess=rng.uniform(8.0, 80.0),
        seed=int(rng.integers(0, 2**31 - 1)),
    )
