"""API keys: created with a random secret, stored as its SHA-256, revoked but never reused.

A key reads ``nr2_<id>_<secret>``: the id finds the row, the secret is compared by hash in
constant time. The secret has 256 random bits, so a fast hash is enough (no password hashing).
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from collections.abc import Callable
from datetime import datetime, timedelta

from sqlalchemy import func, select

from service.errors import NotFound, Unauthorized
from service.store.db import Database
from service.store.jobstore import utcnow
from service.store.tables import ApiKeyRow

KEY_PREFIX = "nr2_"
LAST_USED_RESOLUTION = timedelta(seconds=60)
"""``last_used_at`` is written at most this often per key, not on every request."""


def _digest(secret: str) -> str:
    return hashlib.sha256(secret.encode("utf-8")).hexdigest()


class KeyStore:
    def __init__(self, db: Database, clock: Callable[[], datetime] = utcnow) -> None:
        self.db = db
        self.clock = clock

    def create(self, name: str) -> tuple[ApiKeyRow, str]:
        """A new key; returns its row and the full key (shown once)."""
        name = name.strip()
        if not name or len(name) > 200:
            raise ValueError(f"a key name must have 1 to 200 characters, got {name!r}")
        key_id = secrets.token_hex(6)
        secret = secrets.token_urlsafe(32)
        row = ApiKeyRow(id=key_id, name=name, secret_sha256=_digest(secret), created_at=self.clock())
        with self.db.write() as session:
            session.add(row)
        return row, f"{KEY_PREFIX}{key_id}_{secret}"

    def list(self) -> list[ApiKeyRow]:
        with self.db.read() as session:
            return list(session.execute(select(ApiKeyRow).order_by(ApiKeyRow.created_at)).scalars().all())

    def revoke(self, key_id: str) -> ApiKeyRow:
        """Revoke a key; its jobs stay, visible to no one but the retention sweep.

        Raises:
            NotFound: no key with this id.
        """
        with self.db.write() as session:
            row = session.get(ApiKeyRow, key_id)
            if row is None:
                raise NotFound(f"API key {key_id!r} not found")
            if row.revoked_at is None:
                row.revoked_at = self.clock()
            return row

    def any_exist(self) -> bool:
        """True once any key was ever created (revoked ones count: revoking the last key must not
        open the service to everyone)."""
        with self.db.read() as session:
            return session.execute(select(func.count()).select_from(ApiKeyRow)).scalar_one() > 0

    def verify(self, key: str) -> ApiKeyRow:
        """The live key row for a presented key.

        Raises:
            Unauthorized: malformed, unknown or revoked.
        """
        if not key.startswith(KEY_PREFIX) or key.count("_") < 2:
            raise Unauthorized("the API key is malformed (expected nr2_<id>_<secret>)")
        key_id, secret = key[len(KEY_PREFIX) :].split("_", 1)
        with self.db.read() as session:
            row = session.get(ApiKeyRow, key_id)
        if row is None or not hmac.compare_digest(row.secret_sha256, _digest(secret)):
            raise Unauthorized("the API key is not valid")
        if row.revoked_at is not None:
            raise Unauthorized(f"the API key {key_id} was revoked at {row.revoked_at:%Y-%m-%d %H:%M:%S} UTC")
        now = self.clock()
        if row.last_used_at is None or now - row.last_used_at > LAST_USED_RESOLUTION:
            with self.db.write() as session:
                live = session.get(ApiKeyRow, key_id)
                if live is not None:
                    live.last_used_at = now
        return row
