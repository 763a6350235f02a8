"""The rules every write of the job store follows: the status transitions, the row lock, the log.

Locking: every write first locks the job row (``SELECT ... FOR UPDATE`` on PostgreSQL; on SQLite
the write transaction holds the database's write lock from its start). So a transition reads the
current state and writes the next one with no other writer in between, on any number of API and
worker processes.

Transitions::

    uploading -> queued        commit (scene validated)
    uploading -> canceled      cancel
    uploading -> failed        abandoned upload
    queued    -> running       a worker claims it
    queued    -> canceled      cancel
    queued    -> failed        attempts exhausted
    running   -> succeeded | failed | canceled   the worker finishes
    running   -> queued        its worker stopped answering (re-enqueued, attempt counted)
    running   -> failed        its worker stopped answering too many times
"""

from __future__ import annotations

from collections.abc import Callable
from datetime import UTC, datetime, timedelta

from sqlalchemy import select
from sqlalchemy.orm import Session

from api_schemas.jobs import JobStage, JobStatus
from service.errors import NotFound
from service.redaction import public_text
from service.store.db import Database
from service.store.tables import JobLogRow, JobRow

TRANSITIONS: dict[JobStatus, frozenset[JobStatus]] = {
    JobStatus.uploading: frozenset({JobStatus.queued, JobStatus.canceled, JobStatus.failed}),
    JobStatus.queued: frozenset({JobStatus.running, JobStatus.canceled, JobStatus.failed}),
    JobStatus.running: frozenset({JobStatus.succeeded, JobStatus.failed, JobStatus.canceled, JobStatus.queued}),
    JobStatus.succeeded: frozenset(),
    JobStatus.failed: frozenset(),
    JobStatus.canceled: frozenset(),
}
"""Allowed status changes; anything else is a bug and raises :class:`IllegalTransition`."""


class IllegalTransition(RuntimeError):
    """A write tried a status change :data:`TRANSITIONS` does not allow: a bug in the caller."""

    def __init__(self, job_id: str, current: JobStatus, target: JobStatus) -> None:
        super().__init__(f"job {job_id}: illegal transition {current} -> {target}")
        self.job_id = job_id
        self.current = current
        self.target = target


def utcnow() -> datetime:
    return datetime.now(UTC)


class StoreBase:
    """The database and clock of the store, and the helpers every role's writes share."""

    def __init__(self, db: Database, clock: Callable[[], datetime] = utcnow) -> None:
        self.db = db
        self.clock = clock

    def _lock(self, session: Session, job_id: str, owner: str | None = None) -> JobRow:
        row = session.execute(select(JobRow).where(JobRow.id == job_id).with_for_update()).scalar_one_or_none()
        if row is None or row.deleted_at is not None or (owner is not None and row.owner != owner):
            raise NotFound(f"job {job_id} not found", job_id=job_id)
        return row

    def _touch(self, row: JobRow, now: datetime) -> None:
        row.updated_at = now
        row.version += 1

    def _move(self, row: JobRow, status: JobStatus, now: datetime) -> None:
        current = JobStatus(row.status)
        if status != current and status not in TRANSITIONS[current]:
            raise IllegalTransition(row.id, current, status)
        row.status = status.value
        self._touch(row, now)

    def _log(self, session: Session, row: JobRow, level: str, message: str, now: datetime) -> None:
        # Clients read the log: no absolute server path in it (service.redaction).
        message = public_text(message)
        session.add(JobLogRow(job_id=row.id, seq=row.log_count, time=now, level=level, message=message))
        row.log_count += 1

    def _set_timing(self, row: JobRow, **values: float | None) -> None:
        timings = dict(row.timings or {})
        timings.update({k: v for k, v in values.items() if v is not None})
        row.timings = timings

    def _finish_expiry(self, row: JobRow, now: datetime, retention_seconds: float) -> None:
        row.finished_at = now
        # A deleted job is removed by the next sweep; others are kept for the retention time.
        row.expires_at = now if row.deleted_at is not None else now + timedelta(seconds=retention_seconds)
        row.heartbeat_at = None
        if row.created_at is not None:
            self._set_timing(row, total_seconds=(now - row.created_at).total_seconds())

    def _fail_exhausted(self, session: Session, row: JobRow, now: datetime, max_attempts: int) -> None:
        where = f"during {row.stage}" + (
            f", {row.views_done} of {row.views_total} views done" if row.stage == JobStage.depth else ""
        )
        row.error = (
            f"the job was started {row.attempts} times and its worker stopped each time ({where}) "
            f"without reporting an error; the limit is {max_attempts} attempts. This usually means the "
            "worker ran out of memory and was killed: try a smaller max_dim or num_depth, or a worker "
            "with more memory"
        )
        self._move(row, JobStatus.failed, now)
        row.stage = JobStage.done.value
        row.finished_at = now
        row.heartbeat_at = None
        self._log(session, row, "error", row.error, now)

    def log(self, job_id: str, level: str, message: str) -> None:
        """Append a line to the job's log (no state change)."""
        now = self.clock()
        with self.db.write() as session:
            row = session.execute(select(JobRow).where(JobRow.id == job_id).with_for_update()).scalar_one_or_none()
            if row is None:
                return
            self._log(session, row, level, message, now)
            self._touch(row, now)
