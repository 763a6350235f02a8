"""The torch device of a run, from its name: the one rule of the engine, the fusion and the trainer."""

from __future__ import annotations

import torch

from mvs.errors import ConfigError


def resolve_device(name: str, what: str = "device") -> torch.device:
    """``"auto"`` -> CUDA when available, else the CPU; any other name is passed to ``torch.device``.

    Args:
        name: "auto", "cpu", "cuda", "cuda:1", ...
        what: what the device is for, in the error messages (e.g. "fusion device").

    Raises:
        ConfigError: an unknown device name, or CUDA asked for where there is none.
    """
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError) as exc:
        raise ConfigError(f"{what} {name!r} is not a torch device ({exc})") from exc
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"{what} {name!r} asked for, but CUDA is not available on this machine")
    return device
