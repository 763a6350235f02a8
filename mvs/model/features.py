"""Image standardisation and the full-resolution feature extractor (D2HC "DRENet")."""

from __future__ import annotations

import torch
from torch import nn

from mvs.check import check_shape
from mvs.model.layers import ConvGNReLU


def standardize_images(images: torch.Tensor) -> torch.Tensor:
    """Per-image, per-channel standardisation ``(I - mean) / std``.

    Args:
        images: (..., 3, H, W) uint8 or float in [0, 255].

    Returns:
        (..., 3, H, W) float32 with zero mean and unit variance per channel.
    """
    x = images.float()
    mean = x.mean(dim=(-2, -1), keepdim=True)
    std = x.std(dim=(-2, -1), keepdim=True)
    return (x - mean) / (std + 1e-5)


class FeatureNet(nn.Module):
    """Stacked dilated convolutions at full resolution.

    conv0_0 3->16, conv0_1 16->32, conv0_2 32->32 (dilation 2), then three branches (dilation 1;
    3 then 1; 4 then 1) concatenated and fused 96->32 by a plain convolution.
    """

    def __init__(self, out_channels: int = 32, per_group: int = 8) -> None:
        super().__init__()
        c = out_channels
        self.stem = nn.Sequential(
            ConvGNReLU(3, 16, per_group),
            ConvGNReLU(16, c, per_group),
            ConvGNReLU(c, c, per_group, dilation=2),
        )
        self.branch_a = ConvGNReLU(c, c, per_group)
        self.branch_b = nn.Sequential(ConvGNReLU(c, c, per_group, dilation=3), ConvGNReLU(c, c, per_group))
        self.branch_c = nn.Sequential(ConvGNReLU(c, c, per_group, dilation=4), ConvGNReLU(c, c, per_group))
        self.fuse = nn.Conv2d(3 * c, c, 3, padding=1)
        self.out_channels = c

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) standardised images -> (B, C, H, W) features."""
        check_shape(images, "B 3 H W", "images")
        x = self.stem(images)
        return self.fuse(torch.cat([self.branch_a(x), self.branch_b(x), self.branch_c(x)], dim=1))
