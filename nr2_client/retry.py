"""When to try a request again, and how long to wait first: exponential backoff with jitter,
honouring the server's ``Retry-After``.

Every request of the nr2 API may be repeated safely: reads are reads, a file upload replaces the
file at its path, a commit of a committed job returns it, and job creation carries an
``Idempotency-Key`` so that a repeated create returns the first job.
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field
from datetime import UTC, datetime
from email.utils import parsedate_to_datetime

from mvs.errors import ConfigError

RETRY_STATUSES = frozenset({408, 425, 429, 500, 502, 503, 504})
"""Statuses that say "not now" rather than "not this": timeouts, rate limits, failing upstreams."""


@dataclass(frozen=True)
class RetryPolicy:
    """How often and how patiently a request is repeated.

    Attributes:
        attempts: tries in all (1 = no retry).
        base_seconds: the wait before the second try; it doubles with every further try.
        max_seconds: no wait is longer (also caps the server's ``Retry-After``).
        jitter: each wait is scaled by a random factor in [1 - jitter, 1 + jitter], so that many
            clients do not retry in step.
        statuses: the HTTP statuses that are retried.
        connect_attempts: tries while the server refuses the connection or cannot be resolved
            (nothing listens there: fail within a second instead of after every wait); broken
            connections and timeouts of a server that answered get ``attempts``.
    """

    attempts: int = 6
    base_seconds: float = 0.5
    max_seconds: float = 20.0
    jitter: float = 0.25
    statuses: frozenset[int] = field(default=RETRY_STATUSES)
    connect_attempts: int = 2

    def __post_init__(self) -> None:
        if self.attempts < 1 or self.connect_attempts < 1:
            raise ConfigError(f"retry attempts must be >= 1, got {self.attempts} (connect: {self.connect_attempts})")
        if self.base_seconds < 0 or self.max_seconds < self.base_seconds:
            raise ConfigError(
                f"retry waits need 0 <= base <= max, got base {self.base_seconds} s and max {self.max_seconds} s"
            )
        if not 0.0 <= self.jitter < 1.0:
            raise ConfigError(f"retry jitter must be in [0, 1), got {self.jitter}")

    def delay(self, attempt: int, retry_after: str | None = None, rng: random.Random | None = None) -> float:
        """Seconds to wait after failed try number ``attempt`` (1-based).

        >>> RetryPolicy(jitter=0.0).delay(1), RetryPolicy(jitter=0.0).delay(3)
        (0.5, 2.0)
        >>> RetryPolicy(jitter=0.0).delay(1, retry_after="7")
        7.0
        """
        server = parse_retry_after(retry_after)
        if server is not None:
            return min(server, self.max_seconds)
        wait = min(self.base_seconds * 2 ** (attempt - 1), self.max_seconds)
        factor = 1.0 + (rng or random).uniform(-self.jitter, self.jitter)
        return wait * factor


def gives_up(policy: RetryPolicy, attempt: int, exc: Exception) -> bool:
    """True when try number ``attempt`` that failed with the transport error ``exc`` is the last."""
    import httpx

    if isinstance(exc, httpx.ConnectError) and attempt >= policy.connect_attempts:
        return True
    return attempt >= policy.attempts


def parse_retry_after(value: str | None, now: datetime | None = None) -> float | None:
    """Seconds from a ``Retry-After`` header (delta seconds or an HTTP date); None when absent or bad.

    >>> parse_retry_after("3"), parse_retry_after(None), parse_retry_after("soon")
    (3.0, None, None)
    """
    if value is None:
        return None
    value = value.strip()
    if value.isdigit():
        return float(value)
    try:
        when = parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=UTC)
    return max(0.0, (when - (now or datetime.now(UTC))).total_seconds())
