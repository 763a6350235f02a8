"""API keys as the CLI and the service report them (the secret is shown once, at creation)."""

from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, Field


class ApiKey(BaseModel):
    id: str = Field(description="Public identifier, also the owner of the key's jobs.")
    name: str
    created_at: datetime
    revoked_at: datetime | None = None
    last_used_at: datetime | None = None


class ApiKeyCreated(ApiKey):
    key: str = Field(description="The secret, shown once; only its SHA-256 is stored.")
