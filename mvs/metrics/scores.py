"""Depth-map scores against ground truth: the primitives of ``nr2 evaluate``, ``metrics.json`` and training.

Figures (over the pixels whose ground truth is valid, i.e. finite and > 0):

- ``abs_rel``: mean of ``|d - gt| / gt``;
- ``within_1``, ``within_2``, ``within_5``, ``within_10``: shares of pixels with a relative error below
  1 %, 2 %, 5 %, 10 % (10 %: the robust figure on sensor ground truth such as 7-Scenes');
- ``abs_rel_capped``: mean of ``min(|d - gt| / gt, 1)`` (the per-pixel cap of PatchmatchNet-style tables,
  so that a few wild pixels do not dominate);
- ``coverage``: share of pixels with a prediction.

A missing prediction (depth <= 0 or not finite, e.g. a plane-sweep pixel that no source view sees) counts as
a prediction of 0, i.e. a relative error of 1: holes cost, so a method cannot gain by leaving out hard pixels.

Resolution: the comparison is made at the prediction's resolution. The ground truth is resampled to it by
nearest neighbour through the cameras: prediction pixel ``x`` looks up ground-truth pixel
``round(K_gt K_pred^-1 x)``, where ``K_gt`` is the scene camera scaled to the ground-truth map's size. For a
prediction made by resizing the image (:func:`mvs.scene.prepare_view`) this is a nearest-neighbour resize.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mvs.check import check_shape, require
from mvs.errors import ConfigError
from mvs.io.cams import Camera

THRESHOLDS = (0.01, 0.02, 0.05, 0.10)
"""Relative error thresholds of the ``within_*`` figures."""

@dataclass(frozen=True)
class DepthScores:
    """Sums from which the figures of a set of pixels follow; scores of disjoint sets add up.

    Attributes:
        pixels: pixels with valid ground truth.
        covered: of those, pixels with a prediction.
        rel_sum: sum of the relative errors (1 for a missing prediction).
        below: numbers of pixels with a relative error below each of :data:`THRESHOLDS`.
        rel_capped_sum: sum of the relative errors capped at 1 per pixel.
    """

    pixels: int = 0
    covered: int = 0
    rel_sum: float = 0.0
    below: tuple[int, ...] = (0,) * len(THRESHOLDS)
    rel_capped_sum: float = 0.0

    def __add__(self, other: DepthScores) -> DepthScores:
        return DepthScores(
            self.pixels + other.pixels,
            self.covered + other.covered,
            self.rel_sum + other.rel_sum,
            tuple(a + b for a, b in zip(self.below, other.below, strict=True)),
            self.rel_capped_sum + other.rel_capped_sum,
        )

    @property
    def abs_rel(self) -> float:
        """Mean relative error; NaN without pixels."""
        return self.rel_sum / self.pixels if self.pixels else math.nan

    @property
    def abs_rel_capped(self) -> float:
        """Mean relative error with each pixel's error capped at 1; NaN without pixels."""
        return self.rel_capped_sum / self.pixels if self.pixels else math.nan

    @property
    def coverage(self) -> float:
        """Share of pixels with a prediction; NaN without pixels."""
        return self.covered / self.pixels if self.pixels else math.nan

    def within(self, threshold: float) -> float:
        """Share of pixels with a relative error below ``threshold`` (one of :data:`THRESHOLDS`)."""
        require(threshold in THRESHOLDS, ConfigError, f"threshold must be one of {THRESHOLDS}, got {threshold}")
        return self.below[THRESHOLDS.index(threshold)] / self.pixels if self.pixels else math.nan

    def figures(self) -> dict[str, float]:
        """``abs_rel``, ``within_1`` .. ``within_10``, ``abs_rel_capped``, ``coverage`` (NaN without pixels)."""
        out = {"abs_rel": self.abs_rel}
        out.update({_within_key(t): self.within(t) for t in THRESHOLDS})
        out["abs_rel_capped"] = self.abs_rel_capped
        out["coverage"] = self.coverage
        return out


def _within_key(threshold: float) -> str:
    return f"within_{round(threshold * 100):d}"


FIGURES = ("abs_rel", *(_within_key(t) for t in THRESHOLDS), "abs_rel_capped", "coverage")
"""The names of the figures, in table order."""


def depth_scores(depth: np.ndarray, gt: np.ndarray) -> DepthScores:
    """Score one predicted depth map against ground truth at the same resolution.

    Args:
        depth: (H, W) predicted metric depth; <= 0 or non-finite = no prediction.
        gt: (H, W) ground-truth depth; <= 0 or non-finite = unknown (pixel not scored).

    Returns:
        The sums over the pixels with valid ground truth.
    """
    check_shape(depth, "H W", "depth")
    check_shape(gt, "H W", "gt", {"H": depth.shape[0], "W": depth.shape[1]})
    gt = np.asarray(gt, dtype=np.float64)
    pred = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(gt) & (gt > 0)
    gt_v, pred_v = gt[valid], pred[valid]
    predicted = np.isfinite(pred_v) & (pred_v > 0)
    rel = np.where(predicted, np.abs(np.where(predicted, pred_v, 0.0) - gt_v) / gt_v, 1.0)
    return DepthScores(
        pixels=int(valid.sum()),
        covered=int(predicted.sum()),
        rel_sum=float(rel.sum()),
        below=tuple(int((rel < t).sum()) for t in THRESHOLDS),
        rel_capped_sum=float(np.minimum(rel, 1.0).sum()),
    )


def resample_gt(gt: np.ndarray, gt_cam: Camera, pred_cam: Camera, pred_size: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour ground truth at the prediction's pixels.

    Args:
        gt: (Hg, Wg) ground-truth depth.
        gt_cam: the camera at the ground truth's resolution.
        pred_cam: the camera of the prediction (same pose, K at the prediction's resolution).
        pred_size: (W, H) of the prediction.

    Returns:
        (H, W) float32; 0 where the pixel falls outside the ground-truth map.
    """
    check_shape(gt, "Hg Wg", "gt")
    width, height = pred_size
    if (width, height) == (gt.shape[1], gt.shape[0]) and np.allclose(gt_cam.K, pred_cam.K, atol=1e-9):
        return np.asarray(gt, dtype=np.float32)
    gt_K_pred = gt_cam.K @ np.linalg.inv(pred_cam.K)
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    pixels = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    mapped = gt_K_pred @ pixels
    cols = np.floor(mapped[0] / mapped[2] + 0.5).astype(np.int64)
    rows = np.floor(mapped[1] / mapped[2] + 0.5).astype(np.int64)
    inside = (cols >= 0) & (cols < gt.shape[1]) & (rows >= 0) & (rows < gt.shape[0])
    out = np.zeros(width * height, dtype=np.float32)
    out[inside] = gt[rows[inside], cols[inside]]
    return out.reshape(height, width)
