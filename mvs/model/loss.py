"""Training loss: cross-entropy against the depth bin nearest the ground truth (paper §3.4)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from mvs.check import check_shapes


def depth_to_bin(gt_depth: torch.Tensor, depths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Index of the plane nearest to the ground truth in inverse depth, and the valid mask.

    Args:
        gt_depth: (B, H, W) metric ground truth; <= 0 or non-finite means unknown.
        depths: (B, D) plane depths in sweep order, uniform in inverse depth.

    Returns:
        index: (B, H, W) long plane index into ``depths``; valid: (B, H, W) bool, GT inside the range.
    """
    sizes = check_shapes([(gt_depth, "B H W", "gt_depth"), (depths, "B D", "depths")])
    D = sizes["D"]
    inv_first = 1.0 / depths[:, 0].view(-1, 1, 1)
    inv_last = 1.0 / depths[:, -1].view(-1, 1, 1)
    ok = torch.isfinite(gt_depth) & (gt_depth > 0)
    inv_gt = torch.where(ok, 1.0 / gt_depth.clamp(min=1e-12), torch.zeros_like(gt_depth))
    pos = (inv_gt - inv_first) / (inv_last - inv_first) * (D - 1)
    valid = ok & (pos >= -0.5) & (pos <= D - 0.5)
    index = pos.round().clamp(0, D - 1).long()
    return index, valid


def depth_cross_entropy(logits: torch.Tensor, gt_depth: torch.Tensor, depths: torch.Tensor) -> torch.Tensor:
    """Mean over images of the mean per-pixel cross-entropy on pixels with GT inside the range.

    Args:
        logits: (B, D, H, W) in sweep order.
        gt_depth: (B, H, W) ground truth at the logits' resolution.
        depths: (B, D) plane depths in sweep order.

    Returns:
        scalar loss (zero, with a gradient path, for a batch without valid pixels).
    """
    check_shapes([(logits, "B D H W", "logits"), (gt_depth, "B H W", "gt_depth"), (depths, "B D", "depths")])
    index, valid = depth_to_bin(gt_depth, depths)
    nll = F.cross_entropy(logits.float(), index, reduction="none")  # (B, H, W)
    per_image = (nll * valid).flatten(1).sum(1) / valid.flatten(1).sum(1).clamp(min=1)
    has = valid.flatten(1).any(1)
    if not bool(has.any()):
        return logits.sum() * 0.0
    return per_image[has].mean()
