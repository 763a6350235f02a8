"""At most N uploads of one key in flight at once in this API process (one more gets 429).

An upload holds a slot from its first byte to its answer: ``POST /jobs`` with an archive (received,
extracted and validated in the request) and each ``PUT /jobs/{id}/files/{path}``. The count is per
process: behind several API replicas a key may have N uploads on each.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager

from service.errors import TooManyRequests


class UploadSlots:
    """Counts the uploads in flight per owner."""

    def __init__(self, per_owner: int) -> None:
        self.per_owner = per_owner
        self._lock = threading.Lock()
        self._held: dict[str, int] = {}

    def in_flight(self, owner: str) -> int:
        with self._lock:
            return self._held.get(owner, 0)

    @contextmanager
    def hold(self, owner: str) -> Iterator[None]:
        """One slot of ``owner`` for the duration of the block.

        Raises:
            TooManyRequests: the owner already holds every slot.
        """
        with self._lock:
            held = self._held.get(owner, 0)
            if held >= self.per_owner:
                raise TooManyRequests(
                    f"this key already has {held} uploads in flight, the limit is {self.per_owner} "
                    "(NR2_MAX_UPLOADS_PER_KEY); wait for one to finish, then send again",
                    retry_after=5,
                )
            self._held[owner] = held + 1
        try:
            yield
        finally:
            with self._lock:
                left = self._held[owner] - 1
                if left:
                    self._held[owner] = left
                else:
                    del self._held[owner]
