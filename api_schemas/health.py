"""Liveness and readiness."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel


class Health(BaseModel):
    status: Literal["ok"] = "ok"
    version: str


class Check(BaseModel):
    ok: bool
    detail: str


class Readiness(BaseModel):
    status: Literal["ready", "not ready"]
    checks: dict[str, Check]
    workers: Check | None = None
    """Whether a worker was seen within the stale time; informative, not part of ``status`` (the
    API serves without workers, and workers wait for a ready API)."""
