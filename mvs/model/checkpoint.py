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

OUTPUT_NEUTRAL_KEYS = ("regularizer.head.bias",)
"""Parameters that earlier checkpoints carry and the network no longer has, because no output depends on
them: the head's bias adds one constant to every plane's logit, which cancels in the softmax over planes,
the winner, the confidence and the loss. Dropping them on load leaves every result unchanged."""


def migrate_state_dict(state_dict: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A stored state_dict without the :data:`OUTPUT_NEUTRAL_KEYS` (same order otherwise)."""
    return {k: v for k, v in state_dict.items() if k not in OUTPUT_NEUTRAL_KEYS}


def migrate_optimizer_state(optimizer_state: dict[str, Any], stored_model: dict[str, torch.Tensor],
                            parameter_names: list[str]) -> dict[str, Any]:
    """An optimiser state_dict saved beside ``stored_model``, re-indexed for the current parameters.

    PyTorch optimisers index their per-parameter state by the position in ``model.parameters()``. The
    stored positions follow the stored state_dict's parameter order; the entries of parameters in
    :data:`OUTPUT_NEUTRAL_KEYS` are dropped and the others renumbered.

    Args:
        optimizer_state: ``optimizer.state_dict()`` as saved (one parameter group).
        stored_model: the model state_dict saved with it (parameters and buffers, module order).
        parameter_names: the current model's ``named_parameters()`` names, in order.
    """
    current = set(parameter_names)
    stored_params = [k for k in stored_model if k in current or k in OUTPUT_NEUTRAL_KEYS]
    if not any(k in OUTPUT_NEUTRAL_KEYS for k in stored_params):
        return optimizer_state
    groups = optimizer_state["param_groups"]
    if len(groups) != 1 or len(groups[0]["params"]) != len(stored_params):
        raise CheckpointError(
            f"optimizer state has {[len(g['params']) for g in groups]} parameters in its groups; "
            f"expected one group of {len(stored_params)} to migrate it"
        )
    old_ids = groups[0]["params"]
    kept = [(old_id, name) for old_id, name in zip(old_ids, stored_params, strict=True)
            if name not in OUTPUT_NEUTRAL_KEYS]
    renumber = {old_id: new_id for new_id, (old_id, _) in enumerate(kept)}
    state = {renumber[i]: v for i, v in optimizer_state["state"].items() if i in renumber}
    group = dict(groups[0], params=list(range(len(kept))))
    return {"state": state, "param_groups": [group]}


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
        expected: if given, the checkpoint's config must equal it (apart from the run-time default ``sweep``).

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
        diff = {k: (a[k], b[k]) for k in a if k != "sweep" and a[k] != b[k]}
        if diff:
            text = ", ".join(f"{k}: checkpoint {v[0]} vs expected {v[1]}" for k, v in diff.items())
            raise CheckpointError(f"{path}: checkpoint config does not match the network ({text})")
    model = build_model(cfg)
    try:
        model.load_state_dict(migrate_state_dict(payload["state_dict"]), strict=True)
    except RuntimeError as exc:
        first = str(exc).splitlines()[:6]
        raise CheckpointError(f"{path}: weights do not match the network of its config: {' '.join(first)}") from exc
    model.eval()
    return model, dict(payload.get("meta", {}))
