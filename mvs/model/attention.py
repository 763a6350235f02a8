"""The depth attention module (paper §3.3): block features and the gated block state B(t)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from mvs.check import check_shapes
from mvs.model.layers import ConvGNReLU, ResidualBlock
from mvs.model.precision import fp32, like


class DepthAttention(nn.Module):
    """Distils a block of s depth planes into attention features and updates the block state.

    For every other plane of the block it takes the raw cost map (C_raw channels) and the regularised
    features (C_reg channels, the last cell's hidden state), concatenates them (F_comp), max- and
    average-pools over depth, and maps the result by a convolution and a residual block to F_att.
    The gates G_i, G_f come from a convolution over [F_raw reshaped to (C_raw * s/2) channels, B(t-1)]:
    ``B(t) = G_i * tanh(F_att) + G_f * B(t-1)``.

    Args:
        raw_channels: C_raw, channels of the cost maps. reg_channels: C_reg, of the regularised features.
        block_size: s, planes per block (s/2 of them are sampled).
        state_channels: C_B, channels of F_att and B(t) (those of the non-local cell's hidden state).
        per_group: channels per GroupNorm group.
        scale: downscaling of B(t) against the cost maps (that of the non-local cell's resolution).
    """

    def __init__(
        self,
        raw_channels: int,
        reg_channels: int,
        block_size: int,
        state_channels: int,
        per_group: int,
        scale: int,
    ) -> None:
        super().__init__()
        self.samples = block_size // 2
        self.raw_channels = raw_channels
        self.reg_channels = reg_channels
        self.scale = scale
        comp = raw_channels + reg_channels
        self.att_conv = ConvGNReLU(2 * comp, state_channels, per_group)
        self.att_res = ResidualBlock(state_channels, per_group)
        self.gates = nn.Conv2d(raw_channels * self.samples + state_channels, 2 * state_channels, 3, padding=1)
        self.out_channels = state_channels

    def forward(self, raw: torch.Tensor, reg: torch.Tensor, block_state: torch.Tensor | None) -> torch.Tensor:
        """Update the block state.

        Args:
            raw: (B, C_raw, s/2, H, W) raw cost maps of every other plane of the block (zero-padded).
            reg: (B, C_reg, s/2, H, W) regularised features of the same planes.
            block_state: (B, C_B, H/scale, W/scale) B(t-1), or None for the first block (zero).

        Returns:
            (B, C_B, H/scale, W/scale) B(t).
        """
        sizes = check_shapes([(raw, "B Cr S H W", "raw"), (reg, "B Cg S H W", "reg")])
        B, S = sizes["B"], sizes["S"]
        if self.scale > 1:
            raw = F.avg_pool3d(raw, (1, self.scale, self.scale))
            reg = F.avg_pool3d(reg, (1, self.scale, self.scale))
        comp = torch.cat([raw, reg], dim=1)
        pooled = torch.cat([comp.amax(dim=2), comp.mean(dim=2)], dim=1)
        att = self.att_res(self.att_conv(pooled))
        if block_state is None:
            block_state = torch.zeros_like(att)
        flat_raw = raw.reshape(B, self.raw_channels * S, raw.shape[-2], raw.shape[-1])
        g = fp32(self.gates(torch.cat([flat_raw, like(block_state, flat_raw)], dim=1)))
        g_i, g_f = torch.sigmoid(g).chunk(2, dim=1)
        return g_i * torch.tanh(fp32(att)) + g_f * fp32(block_state)  # B(t) in float32 (mvs.model.precision)
