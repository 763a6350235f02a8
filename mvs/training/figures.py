"""Validation figures: reference image | ground truth | prediction | relative error."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from mvs.previews import colorize_depth, colorize_error


def validation_figure(rows: list[tuple[np.ndarray, np.ndarray, np.ndarray]], path: Path) -> None:
    """Write one row per sample: image (H, W, 3) uint8, GT depth (H, W), predicted depth (H, W)."""
    tiles = []
    for image, gt, pred in rows:
        valid = gt > 0
        ref = gt[valid] if valid.any() else pred.reshape(-1)
        lo, hi = float(ref.min()), float(ref.max())
        err = np.where(valid, np.abs(pred - gt) / np.maximum(gt, 1e-12), np.nan)
        tiles.append(np.concatenate([
            image.astype(np.uint8),
            colorize_depth(np.where(valid, gt, np.nan), lo, hi),
            colorize_depth(pred, lo, hi),
            colorize_error(err, 0.05),
        ], axis=1))
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.concatenate(tiles, axis=0)).resize(
        (tiles[0].shape[1] * 2, len(tiles) * tiles[0].shape[0] * 2), Image.Resampling.NEAREST
    ).save(path)
