"""Checkpoints: ``{format_version, config, state_dict, meta}``, loaded with ``weights_only=True``."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from mvs.errors import CheckpointError, ConfigError
from mvs.model.config import NR2Config
from mvs.model.nr2net import NR2Net, build_model

FORMAT_VERSION = 1
SHIPPED_CHECKPOINT = Path(__file__).resolve().parent.parent / "weights" / "nr2net.pt"
"""The model trained by this project and shipped in the repository."""


def save_checkpoint(path: str | os.PathLike, model: NR2Net, meta: dict[str, Any] | None = None) -> None:
    """Write weights and config (no optimiser state) atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format_version": FORMAT_VERSION,
        "config": model.cfg.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "meta": dict(meta or {}),
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """The raw checkpoint payload, validated for structure.

    Raises:
        CheckpointError: unreadable file or missing keys.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file not found")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt files
        raise CheckpointError(f"{path}: cannot read checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(payload, dict):
        raise CheckpointError(f"{path}: expected a dict payload, got {type(payload).__name__}")
    missing = [k for k in ("format_version", "config", "state_dict") if k not in payload]
    if missing:
        raise CheckpointError(f"{path}: not an nr2 checkpoint (missing {missing})")
    if payload["format_version"] != FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint format {payload['format_version']} is not supported (expected {FORMAT_VERSION})"
        )
    return payload


def load_model(
    path: str | os.PathLike | None = None, expected: NR2Config | None = None
) -> tuple[NR2Net, dict[str, Any]]:
    """Rebuild a network from a checkpoint's stored config and load its weights strictly.

    Args:
        path: the checkpoint; None loads the shipped one.
        expected: if given, the checkpoint's config must equal it (apart from the run-time defaults
            ``num_depth`` and ``sweep``).

    Returns:
        (model in eval mode, meta).

    Raises:
        CheckpointError: unreadable, config invalid or different from ``expected``, or weights that do not fit.
    """
    path = Path(path) if path is not None else SHIPPED_CHECKPOINT
    payload = read_checkpoint(path)
    try:
        cfg = NR2Config.from_dict(payload["config"])
    except (ConfigError, TypeError) as exc:
        raise CheckpointError(f"{path}: invalid network config in checkpoint: {exc}") from exc
    if expected is not None:
        a, b = cfg.to_dict(), expected.to_dict()
        diff = {k: (a[k], b[k]) for k in a if k not in ("num_depth", "sweep") and a[k] != b[k]}
        if diff:
            text = ", ".join(f"{k}: checkpoint {v[0]} vs expected {v[1]}" for k, v in diff.items())
            raise CheckpointError(f"{path}: checkpoint config does not match the network ({text})")
    model = build_model(cfg)
    try:
        model.load_state_dict(payload["state_dict"], strict=True)
    except RuntimeError as exc:
        first = str(exc).splitlines()[:6]
        raise CheckpointError(f"{path}: weights do not match the network of its config: {' '.join(first)}") from exc
    model.eval()
    return model, dict(payload.get("meta", {}))
