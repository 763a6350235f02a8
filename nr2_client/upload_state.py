"""Remembering an upload in progress, so that a new ``nr2 submit`` of the same scene resumes it.

One small JSON file per (server, scene, parameters), written before the job is created: it holds
the ``Idempotency-Key`` of the create request (so a create whose answer was lost returns the same
job when repeated) and, once known, the job id. It is removed when the job is committed.
"""

from __future__ import annotations

import hashlib
import json
import os
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path

from api_schemas.jobs import JobParams

STATE_VERSION = 1


@dataclass
class UploadState:
    """What is known of one upload.

    Attributes:
        server: the server's base URL.
        source: the absolute path of the scene folder or archive.
        params: the job parameters (JSON form).
        idempotency_key: sent with the create request.
        job_id: the job, once created.
    """

    server: str
    source: str
    params: dict
    idempotency_key: str
    job_id: str | None = None
    version: int = STATE_VERSION


def state_path(state_dir: Path, server: str, source: Path, params: JobParams) -> Path:
    """The state file of this (server, scene, parameters)."""
    canonical = json.dumps(
        {"server": server, "source": str(source.resolve()), "params": params.model_dump(mode="json")},
        sort_keys=True,
    )
    return state_dir / f"{hashlib.sha256(canonical.encode()).hexdigest()[:24]}.json"


def new_state(server: str, source: Path, params: JobParams) -> UploadState:
    return UploadState(
        server=server,
        source=str(source.resolve()),
        params=params.model_dump(mode="json"),
        idempotency_key=f"nr2-submit-{uuid.uuid4().hex}",
    )


def load_state(path: Path) -> UploadState | None:
    """The saved state, or None when there is none or it is unreadable (a fresh upload then starts)."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        if data.get("version") != STATE_VERSION:
            return None
        return UploadState(**data)
    except (OSError, ValueError, TypeError):
        return None


def save_state(path: Path, state: UploadState) -> None:
    """Write the state atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(asdict(state), indent=2), encoding="utf-8")
    os.replace(tmp, path)


def clear_state(path: Path) -> None:
    path.unlink(missing_ok=True)
