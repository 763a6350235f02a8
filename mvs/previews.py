"""Colourised previews of depth, confidence and error maps (PNG)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from mvs.io import images
from mvs.io.layout import preview_files

# Anchors of a perceptually ordered dark-blue -> green -> yellow ramp (sampled by eye, not copied from a library).
_RAMP = np.array(
    [
        [48, 18, 59], [65, 69, 171], [70, 117, 237], [57, 162, 252], [27, 207, 212], [36, 236, 166],
        [97, 252, 108], [164, 252, 60], [209, 232, 52], [243, 198, 58], [254, 155, 45], [243, 99, 21],
        [217, 56, 6], [177, 25, 1], [122, 4, 3],
    ],
    dtype=np.float64,
)
_INVALID = np.array([0, 0, 0], dtype=np.uint8)


def apply_ramp(values: np.ndarray) -> np.ndarray:
    """(H, W) values in [0, 1] (NaN = invalid) -> (H, W, 3) uint8 colours, black where invalid."""
    v = np.asarray(values, dtype=np.float64)
    valid = np.isfinite(v)
    t = np.clip(np.where(valid, v, 0.0), 0.0, 1.0) * (len(_RAMP) - 1)
    i0 = np.floor(t).astype(int).clip(0, len(_RAMP) - 2)
    w = (t - i0)[..., None]
    rgb = _RAMP[i0] * (1 - w) + _RAMP[i0 + 1] * w
    out = rgb.round().astype(np.uint8)
    out[~valid] = _INVALID
    return out


def colorize_depth(depth: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """(H, W) depth (<= 0 or NaN = invalid) -> (H, W, 3) uint8, near = dark, in inverse depth over [lo, hi]."""
    d = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0)
    if not valid.any():
        return np.zeros((*d.shape, 3), dtype=np.uint8)
    lo = float(np.percentile(d[valid], 1)) if lo is None else lo
    hi = float(np.percentile(d[valid], 99)) if hi is None else hi
    hi = max(hi, lo * (1 + 1e-6))
    inv = np.where(valid, 1.0 / np.where(valid, d, 1.0), np.nan)
    t = (1.0 / lo - inv) / (1.0 / lo - 1.0 / hi)
    return apply_ramp(t)


def colorize_confidence(confidence: np.ndarray) -> np.ndarray:
    """(H, W) probability in [0, 1] -> (H, W, 3) uint8."""
    return apply_ramp(np.asarray(confidence, dtype=np.float64))


def colorize_error(error: np.ndarray, max_error: float) -> np.ndarray:
    """(H, W) non-negative error (NaN = no ground truth) -> (H, W, 3) uint8, saturating at ``max_error``."""
    return apply_ramp(np.asarray(error, dtype=np.float64) / max_error)


def write_png(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """Write (H, W, 3) uint8 atomically (:func:`mvs.io.images.write_png`), creating the folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images.write_png(path, rgb)


def write_view_previews(out_dir: str | os.PathLike, view_id: int, depth: np.ndarray, confidence: np.ndarray,
                        depth_range: tuple[float, float] | None = None) -> tuple[Path, Path]:
    """``previews/{id:08d}_depth.png`` and ``previews/{id:08d}_confidence.png``; returns both paths."""
    lo, hi = depth_range if depth_range is not None else (None, None)
    dpath, cpath = preview_files(out_dir, view_id)
    write_png(dpath, colorize_depth(depth, lo, hi))
    write_png(cpath, colorize_confidence(confidence))
    return dpath, cpath
