"""The network's configuration: a frozen dataclass saved with the weights."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from mvs.errors import ConfigError

SWEEPS = ("forward", "backward")


@dataclass(frozen=True)
class NR2Config:
    """Every hyper-parameter of NR2-Net.

    Attributes:
        feature_channels: channels of the image features and of the cost map C(d) (paper: 32).
        lstm_hidden: hidden channels of the five ConvLSTM cells of the U-Net (D2HC: 16, 16, 16, 16, 8).
        non_local: True for NR2-Net ("Full"); False gives the paper's recurrent "Baseline".
        non_local_cell: index (0-4) of the ConvLSTM cell that receives the block state B(t-1).
        block_size: s, depth planes per block of the depth attention module (paper: 8).
        attention_channels: channels of F_att and of the block state B (paper: 16).
        num_depth: default number of depth planes (a default for callers; the weights do not depend on it).
        sweep: default sweep direction, "forward" (near to far) or "backward" (far to near).
        gn_channels_per_group: channels per GroupNorm group.
    """

    feature_channels: int = 32
    lstm_hidden: tuple[int, int, int, int, int] = (16, 16, 16, 16, 8)
    non_local: bool = True
    non_local_cell: int = 0
    block_size: int = 8
    attention_channels: int = 16
    num_depth: int = 192
    sweep: str = "forward"
    gn_channels_per_group: int = 8

    def __post_init__(self) -> None:
        if len(self.lstm_hidden) != 5 or any(h < 1 for h in self.lstm_hidden):
            raise ConfigError(f"lstm_hidden must be five positive sizes, got {self.lstm_hidden}")
        if not 0 <= self.non_local_cell <= 4:
            raise ConfigError(f"non_local_cell must be in 0..4, got {self.non_local_cell}")
        if self.block_size < 2 or self.block_size % 2:
            raise ConfigError(f"block_size must be an even number >= 2, got {self.block_size}")
        if self.sweep not in SWEEPS:
            raise ConfigError(f"sweep must be one of {SWEEPS}, got {self.sweep!r}")
        if self.num_depth < 2:
            raise ConfigError(f"num_depth must be >= 2, got {self.num_depth}")
        if self.feature_channels < 1 or self.attention_channels < 1:
            raise ConfigError("feature_channels and attention_channels must be positive")

    @property
    def block_state_channels(self) -> int:
        """Channels of B(t): those of the hidden state of the non-local cell."""
        return self.lstm_hidden[self.non_local_cell]

    def to_dict(self) -> dict[str, Any]:
        """A JSON-compatible dict (tuples become lists)."""
        d = asdict(self)
        d["lstm_hidden"] = list(self.lstm_hidden)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> NR2Config:
        """Rebuild from :meth:`to_dict`; unknown keys are an error."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(f"unknown NR2Config keys {unknown}; known: {sorted(names)}")
        data = dict(data)
        if "lstm_hidden" in data:
            data["lstm_hidden"] = tuple(int(h) for h in data["lstm_hidden"])
        return cls(**data)
