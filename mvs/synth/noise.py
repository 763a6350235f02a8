"""Procedural noise at 3D points: hashed lattice value noise and band-limited fractal sums.

Textures built on this are *solid*: functions of the world position of a surface point, so every
view sees the same pattern on the same surface. Band limiting mimics a camera integrating over a
pixel: an octave whose lattice spacing is below about two pixel footprints fades to its mean, so a
surface seen from far shows the same texture, low-passed to that view's resolution, instead of
aliasing into view-dependent noise.

Convention: ``points`` and ``footprint`` are in the same units (the caller divides world units by a
texture's scale); the lattice spacing of octave ``k`` is ``lacunarity ** -k`` of those units.
"""

from __future__ import annotations

import numpy as np

from mvs.check import check_shape

_PRIME_X = np.uint32(0x8DA6B343)
_PRIME_Y = np.uint32(0xD8163841)
_PRIME_Z = np.uint32(0xCB1AB31F)
_MIX_1 = np.uint32(0x7FEB352D)
_MIX_2 = np.uint32(0x846CA68B)
_TO_UNIT = np.float32(1.0 / 2**24)
# Octave k samples the lattice shifted by k times this vector, so octaves do not share lattice nodes.
_OCTAVE_SHIFT = np.array([17.31, -31.77, 47.13])
# Standard deviation of one octave of value_noise (quintic fade), measured over 1e6 random points;
# fbm divides by it so that its output has a known spread.
_VALUE_NOISE_STD = 0.2002


def _mix(h: np.ndarray) -> np.ndarray:
    """Avalanche a uint32 array (lowbias32 finaliser)."""
    h = h ^ (h >> np.uint32(16))
    h = h * _MIX_1
    h = h ^ (h >> np.uint32(15))
    h = h * _MIX_2
    return h ^ (h >> np.uint32(16))


def _fade(f: np.ndarray) -> np.ndarray:
    """Quintic fade 6f^5 - 15f^4 + 10f^3 (C2-continuous lattice interpolation)."""
    return f * f * f * (f * (f * 6.0 - 15.0) + 10.0)


def value_noise(points: np.ndarray, seed: int) -> np.ndarray:
    """Smooth value noise: hashed random values on the integer lattice, quintic trilinear blend.

    Args:
        points: (N, 3) float coordinates (lattice spacing 1).
        seed: any integer; different seeds give independent fields.

    Returns:
        (N,) float32 in [0, 1), mean 0.5.
    """
    check_shape(points, "N 3", "points")
    base = np.floor(points)
    frac = (points - base).astype(np.float32)
    w1 = _fade(frac)
    w0 = 1.0 - w1
    cell = base.astype(np.int64).astype(np.uint32)  # wraps modulo 2^32, which the hash tolerates
    one = np.uint32(1)
    hx = (cell[:, 0] * _PRIME_X, (cell[:, 0] + one) * _PRIME_X)
    hy = (cell[:, 1] * _PRIME_Y, (cell[:, 1] + one) * _PRIME_Y)
    hz = (cell[:, 2] * _PRIME_Z, (cell[:, 2] + one) * _PRIME_Z)
    salt = np.uint32(seed & 0xFFFFFFFF)
    out = np.zeros(points.shape[0], dtype=np.float32)
    for dx in (0, 1):
        wx = w1[:, 0] if dx else w0[:, 0]
        for dy in (0, 1):
            wxy = wx * (w1[:, 1] if dy else w0[:, 1])
            hxy = hx[dx] ^ hy[dy] ^ salt
            for dz in (0, 1):
                value = (_mix(hxy ^ hz[dz]) >> np.uint32(8)).astype(np.float32) * _TO_UNIT
                out += wxy * (w1[:, 2] if dz else w0[:, 2]) * value
    return out


def octave_weight(wavelength: float | np.ndarray, footprint: np.ndarray | None) -> np.ndarray | float:
    """How much of a feature of the given wavelength survives pixel integration.

    1 for wavelengths of four footprints or more, 0 at two footprints (Nyquist) and below, linear
    in between.

    Args:
        wavelength: scalar or (N,) feature size, same units as ``footprint``.
        footprint: (N,) pixel footprint on the surface, or None for no band limit.
    """
    if footprint is None:
        return 1.0
    return np.clip(wavelength / (2.0 * footprint) - 1.0, 0.0, 1.0)


def fbm(
    points: np.ndarray,
    seed: int,
    octaves: int = 4,
    gain: float = 0.5,
    footprint: np.ndarray | None = None,
    lacunarity: float = 2.0,
) -> np.ndarray:
    """Fractal sum of value noise, band limited by the pixel footprint.

    Args:
        points: (N, 3) coordinates; the first octave has lattice spacing 1.
        seed: noise seed; octave k uses ``seed + k``.
        octaves: number of octaves (>= 1).
        gain: amplitude ratio between successive octaves: 0.3 smooth, 0.5 natural, 0.7 busy.
        footprint: (N,) pixel footprint in the units of ``points``; None disables band limiting.
        lacunarity: frequency ratio between octaves.

    Returns:
        (N,) float32, mean 0.5, standard deviation about 0.17 with all octaves present (less where
        fine octaves are faded out); not clipped.
    """
    check_shape(points, "N 3", "points")
    total = np.zeros(points.shape[0], dtype=np.float32)
    norm_sq = 0.0
    amp = 1.0
    for k in range(octaves):
        freq = lacunarity**k
        weight = octave_weight(1.0 / freq, footprint)
        norm_sq += amp * amp
        if footprint is not None and not np.any(weight > 0):
            amp *= gain
            continue  # finer octaves are faded too, but keep counting their share of the norm
        layer = value_noise(points * freq + k * _OCTAVE_SHIFT, seed + k) - 0.5
        total += (amp * weight * layer).astype(np.float32)
        amp *= gain
    return 0.5 + total * np.float32(0.17 / (_VALUE_NOISE_STD * np.sqrt(norm_sq)))
