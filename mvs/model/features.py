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

    With the defaults (D2HC's): conv0_0 3->16, conv0_1 16->32, conv0_2 32->32 (dilation 2), then three
    branches (dilation 1; 3 then 1; 4 then 1) concatenated and fused 96->32 by a plain convolution.

    Args:
        out_channels: C of the features (``NR2Config.feature_channels``).
        stem_channels: channels of the first convolution (``NR2Config.feature_stem_channels``).
        dilations: of the stem's last convolution and of the two dilated branches (``NR2Config.feature_dilations``).
        per_group: channels per GroupNorm group.
    """

    def __init__(self, out_channels: int, stem_channels: int, dilations: tuple[int, int, int], per_group: int) -> None:
        super().__init__()
        c = out_channels
        d_stem, d_b, d_c = dilations
        self.stem = nn.Sequential(
            ConvGNReLU(3, stem_channels, per_group),
            ConvGNReLU(stem_channels, c, per_group),
            ConvGNReLU(c, c, per_group, dilation=d_stem),
        )
        self.branch_a = ConvGNReLU(c, c, per_group)
        self.branch_b = nn.Sequential(ConvGNReLU(c, c, per_group, dilation=d_b), ConvGNReLU(c, c, per_group))
        self.branch_c = nn.Sequential(ConvGNReLU(c, c, per_group, dilation=d_c), ConvGNReLU(c, c, per_group))
        self.fuse = nn.Conv2d(3 * c, c, 3, padding=1)
        self.out_channels = c

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) standardised images -> (B, C, H, W) features."""
        check_shape(images, "B 3 H W", "images")
        x = self.stem(images)
        return self.fuse(torch.cat([self.branch_a(x), self.branch_b(x), self.branch_c(x)], dim=1))
