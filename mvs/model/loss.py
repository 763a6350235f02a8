"""Training loss: cross-entropy of the depth distribution against the ground truth (paper §3.4).

Two targets (``TrainConfig.loss_target``):

- ``"nearest"`` (the paper): all the target mass on the plane nearest the ground truth in inverse depth. A
  network trained so learns *which* plane, not where between two planes the surface lies: the spread of its
  probabilities around the winner carries its uncertainty, not the sub-plane position, so the sub-plane
  refinement (the probability-weighted mean around the winner) cannot recover more than about half a plane.
- ``"two_hot"``: the target mass split between the two planes that bracket the ground truth, in proportion
  to its fractional position (``1 - f`` and ``f``), so that the ideal distribution's mean *is* the ground
  truth's fractional plane index (the "two-hot" encoding of distributional regression; UniMVSNet's unified
  depth representation rests on the same idea). A ground truth exactly on a plane gives the paper's loss.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from mvs.check import check_shapes, require
from mvs.errors import ConfigError

LOSS_TARGETS = ("nearest", "two_hot")
"""Targets of :func:`depth_cross_entropy`: the paper's nearest plane, or the two bracketing planes."""


def depth_to_position(gt_depth: torch.Tensor, depths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Fractional plane index of the ground truth (uniform in inverse depth), and the valid mask.

    Args:
        gt_depth: (B, H, W) metric ground truth; <= 0 or non-finite means unknown.
        depths: (B, D) plane depths in sweep order, uniform in inverse depth.

    Returns:
        position: (B, H, W) float fractional index, clamped to ``0 .. D - 1``; valid: (B, H, W) bool, GT
        within half a plane of the range.
    """
    sizes = check_shapes([(gt_depth, "B H W", "gt_depth"), (depths, "B D", "depths")])
    D = sizes["D"]
    inv_first = 1.0 / depths[:, 0].view(-1, 1, 1)
    inv_last = 1.0 / depths[:, -1].view(-1, 1, 1)
    ok = torch.isfinite(gt_depth) & (gt_depth > 0)
    inv_gt = torch.where(ok, 1.0 / gt_depth.clamp(min=1e-12), torch.zeros_like(gt_depth))
    pos = (inv_gt - inv_first) / (inv_last - inv_first) * (D - 1)
    valid = ok & (pos >= -0.5) & (pos <= D - 0.5)
    return pos.clamp(0, D - 1), valid


def depth_to_bin(gt_depth: torch.Tensor, depths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Index of the plane nearest to the ground truth in inverse depth, and the valid mask.

    Args:
        gt_depth: (B, H, W) metric ground truth; <= 0 or non-finite means unknown.
        depths: (B, D) plane depths in sweep order, uniform in inverse depth.

    Returns:
        index: (B, H, W) long plane index into ``depths``; valid: (B, H, W) bool, GT inside the range.
    """
    position, valid = depth_to_position(gt_depth, depths)
    return position.round().long(), valid


def depth_cross_entropy(
    logits: torch.Tensor, gt_depth: torch.Tensor, depths: torch.Tensor, target: str = "nearest"
) -> torch.Tensor:
    """Mean over images of the mean per-pixel cross-entropy on pixels with GT inside the range.

    Args:
        logits: (B, D, H, W) in sweep order.
        gt_depth: (B, H, W) ground truth at the logits' resolution.
        depths: (B, D) plane depths in sweep order.
        target: ``"nearest"`` (the paper) or ``"two_hot"`` (see the module docstring).

    Returns:
        scalar loss (zero, with a gradient path, for a batch without valid pixels).

    Raises:
        ConfigError: an unknown target.
    """
    check_shapes([(logits, "B D H W", "logits"), (gt_depth, "B H W", "gt_depth"), (depths, "B D", "depths")])
    require(target in LOSS_TARGETS, ConfigError, f"loss target must be one of {LOSS_TARGETS}, got {target!r}")
    if target == "nearest":
        index, valid = depth_to_bin(gt_depth, depths)
        nll = F.cross_entropy(logits.float(), index, reduction="none")  # (B, H, W)
    else:
        position, valid = depth_to_position(gt_depth, depths)
        num_depth = logits.shape[1]
        low = position.floor().clamp(max=max(num_depth - 2, 0)).long()  # (B, H, W)
        upper_share = position - low  # in [0, 1]
        log_prob = F.log_softmax(logits.float(), dim=1)
        lp_low = log_prob.gather(1, low.unsqueeze(1)).squeeze(1)
        lp_high = log_prob.gather(1, (low + 1).clamp(max=num_depth - 1).unsqueeze(1)).squeeze(1)
        nll = -((1 - upper_share) * lp_low + upper_share * lp_high)  # (B, H, W)
    per_image = (nll * valid).flatten(1).sum(1) / valid.flatten(1).sum(1).clamp(min=1)
    has = valid.flatten(1).any(1)
    if not bool(has.any()):
        return logits.sum() * 0.0
    return per_image[has].mean()
