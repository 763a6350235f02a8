"""Adaptive view weights and the view-weighted variance cost map C(d) (paper §3.1)."""

from __future__ import annotations

import torch
from torch import nn

import mvs.model.precision as precision
from mvs.check import check_shapes
from mvs.model.layers import group_norm


class ViewWeightNet(nn.Module):
    """Pixel-wise visibility weight of one source view from its squared feature difference.

    conv 3x3 C->hidden + GN + ReLU, a residual block of two 1x1 convs with GN, conv 1x1 hidden->1, sigmoid
    (``hidden``: ``NR2Config.view_weight_hidden``, 4; ``per_group``: ``NR2Config.view_weight_channels_per_group``, 2).
    """

    def __init__(self, in_channels: int, hidden: int, per_group: int) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.conv_in = nn.Conv2d(in_channels, hidden, 3, padding=1, bias=False)
        self.norm_in = group_norm(hidden, per_group)
        self.res1 = nn.Conv2d(hidden, hidden, 1, bias=False)
        self.res_norm1 = group_norm(hidden, per_group)
        self.res2 = nn.Conv2d(hidden, hidden, 1, bias=False)
        self.res_norm2 = group_norm(hidden, per_group)
        self.conv_out = nn.Conv2d(hidden, 1, 1)

    def forward(self, sq_diff: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) squared feature difference -> (B, 1, H, W) weight in (0, 1)."""
        x = torch.relu(self.norm_in(self.conv_in(sq_diff)))
        y = torch.relu(self.res_norm1(self.res1(x)))
        x = torch.relu(x + self.res_norm2(self.res2(y)))
        return torch.sigmoid(self.conv_out(x))


def cost_maps(ref_feat: torch.Tensor, warped: list[torch.Tensor], view_weight: ViewWeightNet) -> torch.Tensor:
    """C(d) = sum_i (1 + w_i(d)) * (F_i(d) - F_0)^2 / (N - 1) for a chunk of planes.

    Args:
        ref_feat: (B, C, H, W) reference features F_0.
        warped: N-1 tensors (B, C, Db, H, W), source features warped to Db depth planes.
        view_weight: the view-weight network.

    Returns:
        (B, C, Db, H, W) cost maps.
    """
    total = None
    for i, w_feat in enumerate(warped):
        sizes = check_shapes([(ref_feat, "B C H W", "ref_feat"), (w_feat, "B C Db H W", f"warped[{i}]")])
        B, C, Db, H, W = (sizes[k] for k in ("B", "C", "Db", "H", "W"))
        sq = (w_feat - ref_feat.unsqueeze(2)) ** 2
        flat = sq.permute(0, 2, 1, 3, 4).reshape(B * Db, C, H, W)
        with precision.cost_region(flat.device.type):
            weight = view_weight(flat).reshape(B, Db, 1, H, W).permute(0, 2, 1, 3, 4)
        term = (1.0 + weight) * sq
        total = term if total is None else total + term
    if total is None:
        raise ValueError("cost_maps needs at least one source view")
    return total / len(warped)
