"""Small building blocks shared by the network's modules."""

from __future__ import annotations

import torch
from torch import nn


def group_norm(channels: int, per_group: int) -> nn.GroupNorm:
    """GroupNorm with ``per_group`` channels per group (at least one group)."""
    return nn.GroupNorm(max(1, channels // per_group), channels)


class ConvGNReLU(nn.Sequential):
    """3x3 (or k x k) convolution, GroupNorm, ReLU. Input (B, C_in, H, W) -> (B, C_out, H, W)."""

    def __init__(self, c_in: int, c_out: int, per_group: int, kernel: int = 3, dilation: int = 1) -> None:
        pad = dilation * (kernel // 2)
        super().__init__(
            nn.Conv2d(c_in, c_out, kernel, padding=pad, dilation=dilation, bias=False),
            group_norm(c_out, per_group),
            nn.ReLU(inplace=True),
        )
        self.out_channels = c_out


class ResidualBlock(nn.Module):
    """Two convolutions with GroupNorm and an identity skip. (B, C, H, W) -> (B, C, H, W)."""

    def __init__(self, channels: int, per_group: int, kernel: int = 3) -> None:
        super().__init__()
        pad = kernel // 2
        self.conv1 = nn.Conv2d(channels, channels, kernel, padding=pad, bias=False)
        self.norm1 = group_norm(channels, per_group)
        self.conv2 = nn.Conv2d(channels, channels, kernel, padding=pad, bias=False)
        self.norm2 = group_norm(channels, per_group)
        self.out_channels = channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.relu(self.norm1(self.conv1(x)))
        return torch.relu(x + self.norm2(self.conv2(y)))
