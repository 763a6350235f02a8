"""Training-time photometric changes between the views of a sample: what breaks matching on real photos.

Real photo sets differ from view to view in exposure (auto-exposure, clouds), tone curve, white
balance and vignetting, and objects are often shot on a dark background. The generator renders some of
this; :func:`photometric_jitter` adds stronger, per-view changes to a sample at training time, so the
same cached scene is seen under new conditions every time it is drawn. Geometry and ground truth are
untouched.
"""

from __future__ import annotations

import numpy as np

from mvs.check import check_shapes


def photometric_jitter(images: np.ndarray, gt_depths: np.ndarray, rng: np.random.Generator,
                       dark_background: bool) -> np.ndarray:
    """Per-view exposure, gamma, white balance and vignetting (and optionally a black background).

    Args:
        images: (N, H, W, 3) uint8 views of one sample.
        gt_depths: (N, H, W) float32 ground-truth depth of those views (0 = nothing hit: background).
        rng: random source.
        dark_background: darken every view's background (pixels without ground truth) to near black.

    Returns:
        (N, H, W, 3) uint8, the changed views (saturating at 0 and 255 like a camera).
    """
    check_shapes([(images, "N H W 3", "images"), (gt_depths, "N H W", "gt_depths")])
    n, h, w, _ = images.shape
    x = images.astype(np.float32) / 255.0
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xx - (w - 1) / 2) ** 2 + (yy - (h - 1) / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
    base_gain = float(np.exp(rng.normal(0.0, 0.3)))  # the whole set brighter or darker
    floor = float(rng.uniform(0.02, 0.12))
    out = np.empty_like(images)
    for i in range(n):
        v = x[i]
        if dark_background:
            bg = gt_depths[i] <= 0
            v = np.where(bg[..., None], v * floor, v)
        gain = base_gain * float(np.exp(rng.normal(0.0, 0.2)))  # exposure change between views
        balance = np.exp(rng.normal(0.0, 0.04, size=3)).astype(np.float32)
        gamma = float(np.exp(rng.normal(0.0, 0.12)))
        vignette = 1.0 - float(rng.uniform(0.0, 0.35)) * r2
        v = np.clip(v * gain * balance * vignette[..., None], 0.0, 1.0) ** gamma
        out[i] = np.clip(np.round(v * 255.0), 0, 255).astype(np.uint8)
    return out
