"""The network's configuration: a frozen dataclass saved with the weights."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from mvs.errors import ConfigError

SWEEPS = ("forward", "backward")


@dataclass(frozen=True)
class NR2Config:
    """Every hyper-parameter of NR2-Net; :func:`mvs.model.nr2net.build_model` builds the network from it.

    Attributes:
        feature_channels: channels of the image features and of the cost map C(d) (paper: 32).
        feature_stem_channels: channels of the feature extractor's first convolution (D2HC: 16).
        feature_dilations: dilation of the feature stem's last convolution and of the two dilated branches
            (D2HC: 2, 3, 4).
        view_weight_hidden: channels inside the view-weight network (4).
        view_weight_channels_per_group: channels per GroupNorm group of the view-weight network (2).
        lstm_hidden: hidden channels of the five ConvLSTM cells of the U-Net (D2HC: 16, 16, 16, 16, 8).
        non_local: True for NR2-Net ("Full"); False gives the paper's recurrent "Baseline".
        non_local_cell: index (0-4) of the ConvLSTM cell that receives the block state B(t-1); the depth
            attention's F_att and B(t) have that cell's hidden channels (paper: 16).
        block_size: s, depth planes per block of the depth attention module (paper: 8).
        sweep: default sweep direction, "forward" (near to far) or "backward" (far to near).
        gn_channels_per_group: channels per GroupNorm group (features, U-Net, attention).

    The number of depth planes is not a property of the network (the weights do not depend on it): it is a
    parameter of each run (:data:`mvs.params.NUM_DEPTH`).
    """

    feature_channels: int = 32
    lstm_hidden: tuple[int, int, int, int, int] = (16, 16, 16, 16, 8)
    non_local: bool = True
    non_local_cell: int = 0
    block_size: int = 8
    sweep: str = "forward"
    gn_channels_per_group: int = 8
    feature_stem_channels: int = 16
    feature_dilations: tuple[int, int, int] = (2, 3, 4)
    view_weight_hidden: int = 4
    view_weight_channels_per_group: int = 2

    def __post_init__(self) -> None:
        if len(self.lstm_hidden) != 5 or any(h < 1 for h in self.lstm_hidden):
            raise ConfigError(f"lstm_hidden must be five positive sizes, got {self.lstm_hidden}")
        if not 0 <= self.non_local_cell <= 4:
            raise ConfigError(f"non_local_cell must be in 0..4, got {self.non_local_cell}")
        if self.block_size < 2 or self.block_size % 2:
            raise ConfigError(f"block_size must be an even number >= 2, got {self.block_size}")
        if self.sweep not in SWEEPS:
            raise ConfigError(f"sweep must be one of {SWEEPS}, got {self.sweep!r}")
        sizes = {"feature_channels": self.feature_channels, "feature_stem_channels": self.feature_stem_channels,
                 "view_weight_hidden": self.view_weight_hidden, "gn_channels_per_group": self.gn_channels_per_group,
                 "view_weight_channels_per_group": self.view_weight_channels_per_group}
        bad = {k: v for k, v in sizes.items() if v < 1}
        if bad:
            raise ConfigError(f"{', '.join(bad)} must be positive, got {bad}")
        if len(self.feature_dilations) != 3 or any(d < 1 for d in self.feature_dilations):
            raise ConfigError(f"feature_dilations must be three dilations >= 1, got {self.feature_dilations}")

    def to_dict(self) -> dict[str, Any]:
        """A JSON-compatible dict (tuples become lists)."""
        d = asdict(self)
        d["lstm_hidden"] = list(self.lstm_hidden)
        d["feature_dilations"] = list(self.feature_dilations)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> NR2Config:
        """Rebuild from :meth:`to_dict`, also the dict of an older version (see :data:`REMOVED_FIELDS`).

        Fields added since a dict was written take their defaults, which are the values the network had
        before they became fields, so an older checkpoint rebuilds the network it was trained with.

        Raises:
            ConfigError: unknown keys, or a removed field whose value the network can no longer have.
        """
        data = dict(data)
        for name, check in REMOVED_FIELDS.items():
            if name in data:
                check(data, data.pop(name))
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(f"unknown NR2Config keys {unknown}; known: {sorted(names)}")
        for name in ("lstm_hidden", "feature_dilations"):
            if name in data:
                data[name] = tuple(int(h) for h in data[name])
        return cls(**data)


def _removed_num_depth(data: dict[str, Any], value: Any) -> None:
    """``num_depth`` (removed): a default for callers that nothing read; the planes are a run's parameter."""


def _removed_attention_channels(data: dict[str, Any], value: Any) -> None:
    """``attention_channels`` (removed): the attention's channels always were the non-local cell's hidden
    channels, whatever this field said; a stored value that differs described a network that never existed."""
    defaults = NR2Config()
    hidden = data.get("lstm_hidden", defaults.lstm_hidden)
    cell = data.get("non_local_cell", defaults.non_local_cell)
    if len(hidden) == 5 and 0 <= cell <= 4 and int(value) != int(hidden[cell]):
        raise ConfigError(
            f"attention_channels={value} (a removed field) differs from lstm_hidden[non_local_cell]={hidden[cell]}, "
            "the channels of the depth attention; drop the field or set it to that value"
        )


REMOVED_FIELDS = {"num_depth": _removed_num_depth, "attention_channels": _removed_attention_channels}
"""Fields of earlier versions, dropped on load (each function checks the stored value may be dropped)."""
