"""ConvLSTM cells: the vanilla cell and the non-local cell of NR2-Net (paper §3.2).

The gate convolution over the concatenation ``[x, h]`` is split into an input part ``W_x * x`` (with the
biases) and a hidden part ``W_h * h``; the two are the same linear map as one convolution over the
concatenation. The input part does not depend on the recurrent state, so it can be computed for a
whole block of depth planes at once (:meth:`ConvLSTMCell.input_gates`); only the hidden part is sequential.
"""

from __future__ import annotations

import torch
from torch import nn

from mvs.model.precision import fp32, like

LSTMState = tuple[torch.Tensor, torch.Tensor]
"""(h, c): hidden state and cell state, each (B, hidden, H, W); c is kept in float32."""


class ConvLSTMCell(nn.Module):
    """A 3x3 ConvLSTM cell with gates i, f, o, g, no peepholes, zero initial state.

    With ``block_channels > 0`` it is the non-local cell: its cell state also receives
    ``A(d) * B(t-1)`` with the depth attention gate ``A(d) = sigmoid(W_a * [x, B(t-1)] + b_a)``.
    """

    def __init__(self, in_channels: int, hidden: int, block_channels: int = 0, kernel: int = 3) -> None:
        super().__init__()
        pad = kernel // 2
        self.hidden = hidden
        self.block_channels = block_channels
        self.non_local = block_channels > 0
        self.conv_x = nn.Conv2d(in_channels, 4 * hidden, kernel, padding=pad)
        self.conv_h = nn.Conv2d(hidden, 4 * hidden, kernel, padding=pad, bias=False)
        if self.non_local:
            if block_channels != hidden:
                raise ValueError(f"block state channels ({block_channels}) must equal hidden ({hidden})")
            # The attention gate A(d) = sigmoid(W_a * [x, B(t-1)] + b_a), split like the other gates.
            self.conv_a_x = nn.Conv2d(in_channels, hidden, kernel, padding=pad)
            self.conv_a_block = nn.Conv2d(block_channels, hidden, kernel, padding=pad, bias=False)
        self.out_channels = hidden

    def input_gates(self, x: torch.Tensor) -> torch.Tensor:
        """The state-independent part of the gates.

        Args:
            x: (B, C_in, H, W) input (any leading batch of planes folded into B).

        Returns:
            (B, G, H, W) pre-activations, G = 4*hidden (+ hidden for the attention gate).
        """
        if self.non_local:
            return torch.cat([self.conv_x(x), self.conv_a_x(x)], dim=1)
        return self.conv_x(x)

    def step(
        self, x_gates: torch.Tensor, state: LSTMState | None, block_state: torch.Tensor | None = None
    ) -> LSTMState:
        """One recurrent step.

        Args:
            x_gates: (B, G, H, W) from :meth:`input_gates`.
            state: previous (h, c), each (B, hidden, H, W), or None for the zero state.
            block_state: (B, hidden, H, W) B(t-1) for the non-local cell; None means zero.

        Returns:
            the new (h, c).
        """
        hd = self.hidden
        gates = x_gates[:, : 4 * hd]
        if state is not None:
            gates = gates + self.conv_h(state[0])
        gates = fp32(gates)  # the non-linearities and the cell state in float32 (mvs.model.precision)
        i, f, o, g = torch.split(gates, hd, dim=1)
        i, f, o, g = torch.sigmoid(i), torch.sigmoid(f), torch.sigmoid(o), torch.tanh(g)
        c = i * g if state is None else f * state[1] + i * g
        if self.non_local and block_state is not None:
            attn = x_gates[:, 4 * hd :] + self.conv_a_block(block_state)
            c = c + torch.sigmoid(fp32(attn)) * fp32(block_state)
        h = o * torch.tanh(c)
        return like(h, x_gates), c

    def forward(self, x: torch.Tensor, state: LSTMState | None, block_state: torch.Tensor | None = None) -> LSTMState:
        """:meth:`input_gates` then :meth:`step`."""
        return self.step(self.input_gates(x), state, block_state)
