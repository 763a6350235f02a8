"""The recurrent 2D U-Net of five ConvLSTM cells that regularises the cost maps plane by plane.

Resolution of the cells: H -> H/2 -> H/4 -> H/2 -> H (2x2 max-pool down; 3x3 stride-2 transposed
convolution + GN + ReLU up; skips concatenated). Inputs of the cells, with the default config:
[32, 16, 16, 32, 32]; hidden [16, 16, 16, 16, 8]. A 3x3 convolution maps the last hidden state to one
logit per pixel. That convolution has no bias: a constant added to every plane's logit cancels in
the softmax over planes (and in the winner, the log-sum-exp difference and the training loss), so a
bias would be a parameter with a gradient of exactly zero. Checkpoints written before it was dropped
are migrated on load (``mvs.model.checkpoint.migrate_state_dict``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from mvs.model.convlstm import ConvLSTMCell, LSTMState
from mvs.model.layers import group_norm

CELL_SCALES = (1, 2, 4, 2, 1)
"""Downscaling factor of each cell's resolution."""


class Upsample(nn.Sequential):
    """Transposed conv (3x3, stride 2, output_padding 1) + GN + ReLU: (B, C, H, W) -> (B, C, 2H, 2W)."""

    def __init__(self, channels: int, per_group: int) -> None:
        super().__init__(
            nn.ConvTranspose2d(channels, channels, 3, stride=2, padding=1, output_padding=1, bias=False),
            group_norm(channels, per_group),
            nn.ReLU(inplace=True),
        )


class RecurrentUNet(nn.Module):
    """Five ConvLSTM cells in a U-Net; one of them is non-local when ``non_local_cell`` is given.

    Args:
        in_channels: channels of the cost maps (the features').
        hidden: hidden channels of the five cells (``NR2Config.lstm_hidden``).
        non_local_cell: index of the cell that receives the block state B(t-1), or None (no attention).
        per_group: channels per GroupNorm group of the upsampling layers.
    """

    def __init__(
        self, in_channels: int, hidden: tuple[int, int, int, int, int], non_local_cell: int | None, per_group: int
    ) -> None:
        super().__init__()
        h = hidden
        inputs = (in_channels, h[0], h[1], h[2] + h[1], h[3] + h[0])
        nl = -1 if non_local_cell is None else non_local_cell
        self.cells = nn.ModuleList(
            ConvLSTMCell(inputs[k], h[k], block_channels=h[k] if k == nl else 0) for k in range(len(CELL_SCALES))
        )
        self.up1 = Upsample(h[2], per_group)
        self.up2 = Upsample(h[3], per_group)
        self.head = nn.Conv2d(h[4], 1, 3, padding=1, bias=False)  # no bias: see the module docstring
        self.non_local_cell = nl
        self.out_channels = h[4]
        """Channels of the regularised features (the last cell's hidden state)."""

    @property
    def first(self) -> ConvLSTMCell:
        """The full-resolution cell that reads the cost map (its input gates can be batched over planes)."""
        return self.cells[0]

    @property
    def block_state_channels(self) -> int:
        """Channels of B(t): the hidden channels of the non-local cell (0 without one)."""
        return self.cells[self.non_local_cell].hidden if self.non_local_cell >= 0 else 0

    @property
    def block_state_scale(self) -> int:
        """Downscaling of B(t) against the cost maps: that of the non-local cell's resolution (1 without one)."""
        return CELL_SCALES[self.non_local_cell] if self.non_local_cell >= 0 else 1

    def initial_states(self) -> list[LSTMState | None]:
        """The zero state of every cell (None), before the first plane."""
        return [None] * len(self.cells)

    def step(
        self,
        x0_gates: torch.Tensor,
        states: list[LSTMState | None],
        block_state: torch.Tensor | None,
    ) -> tuple[torch.Tensor, list[LSTMState | None], torch.Tensor]:
        """Regularise one cost map.

        Args:
            x0_gates: (B, G, H, W) input gates of the first cell for this plane (``first.input_gates``).
            states: the five cells' (h, c) of the previous plane (None = zero state).
            block_state: (B, C_B, H/s_k, W/s_k) B(t-1) for the non-local cell k, or None.

        Returns:
            logit: (B, 1, H, W) the regularised cost C_r(d) as one logit per pixel;
            the new states; and the last hidden state (B, hidden[4], H, W) (the regularised features).
        """

        def bs(k: int) -> torch.Tensor | None:
            return block_state if k == self.non_local_cell else None

        c = self.cells
        s0 = c[0].step(x0_gates, states[0], bs(0))
        s1 = c[1](F.max_pool2d(s0[0], 2), states[1], bs(1))
        s2 = c[2](F.max_pool2d(s1[0], 2), states[2], bs(2))
        s3 = c[3](torch.cat([self.up1(s2[0]), s1[0]], dim=1), states[3], bs(3))
        s4 = c[4](torch.cat([self.up2(s3[0]), s0[0]], dim=1), states[4], bs(4))
        return self.head(s4[0]), [s0, s1, s2, s3, s4], s4[0]
