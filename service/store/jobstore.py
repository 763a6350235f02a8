"""Job state transitions, each one transaction on a locked job row.

Locking: every write first locks the job row (``SELECT ... FOR UPDATE`` on PostgreSQL; on SQLite
the write transaction holds the database's write lock from its start). So a transition reads the
current state and writes the next one with no other writer in between, on any number of API and
worker processes.

Transitions::

    uploading -> queued        commit (scene validated)
    uploading -> canceled      cancel
    queued    -> running       a worker claims it
    queued    -> canceled      cancel
    queued    -> failed        attempts exhausted
    running   -> succeeded | failed | canceled   the worker finishes
    running   -> queued        its worker stopped answering (re-enqueued, attempt counted)
    running   -> failed        its worker stopped answering too many times
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from enum import StrEnum
from typing import Any

from sqlalchemy import delete, func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from api_schemas.jobs import STAGE_PERCENT, JobStage, JobStatus
from service.errors import Conflict, IdempotencyMismatch, InvalidUpload, NotFound, PayloadTooLarge
from service.redaction import public_text
from service.store.db import Database
from service.store.tables import ArtifactRow, JobFileRow, JobLogRow, JobRow, JobViewRow

TRANSITIONS: dict[JobStatus, frozenset[JobStatus]] = {
    JobStatus.uploading: frozenset({JobStatus.queued, JobStatus.canceled, JobStatus.failed}),
    JobStatus.queued: frozenset({JobStatus.running, JobStatus.canceled, JobStatus.failed}),
    JobStatus.running: frozenset({JobStatus.succeeded, JobStatus.failed, JobStatus.canceled, JobStatus.queued}),
    JobStatus.succeeded: frozenset(),
    JobStatus.failed: frozenset(),
    JobStatus.canceled: frozenset(),
}
"""Allowed status changes; anything else is a bug and raises."""


def utcnow() -> datetime:
    return datetime.now(UTC)


@dataclass(frozen=True)
class FileEntry:
    """An input file stored at ``jobs/{job_id}/input/{path}``."""

    path: str
    size: int
    sha256: str


@dataclass(frozen=True)
class ArtifactEntry:
    """A result file stored at ``key``."""

    name: str
    kind: str
    key: str
    size: int
    sha256: str
    view_id: int | None = None


class ClaimOutcome(StrEnum):
    claimed = "claimed"
    """This worker now runs the job."""
    busy = "busy"
    """Another worker runs it and its heartbeat is fresh: try again later."""
    finished = "finished"
    """The job is already succeeded, failed or canceled (or was just canceled/failed here)."""
    gone = "gone"
    """No such job (deleted or expired)."""
    not_ready = "not_ready"
    """The job is still uploading."""


@dataclass(frozen=True)
class Claim:
    outcome: ClaimOutcome
    job: JobRow | None
    attempt: int = 0


class LostClaim(Exception):
    """The job is no longer this worker's (canceled and deleted, or re-claimed after a stall)."""


class JobStore:
    """The only code that writes job rows."""

    def __init__(self, db: Database, clock: Callable[[], datetime] = utcnow) -> None:
        self.db = db
        self.clock = clock

    # ----------------------------------------------------------------- helpers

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
            raise RuntimeError(f"job {row.id}: illegal transition {current} -> {status}")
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

    # ----------------------------------------------------------------- creation and uploads

    def create(
        self,
        *,
        job_id: str,
        owner: str,
        params: dict[str, Any],
        idempotency_key: str | None,
        request_hash: str | None,
        upload_ttl_seconds: float,
    ) -> tuple[JobRow, bool]:
        """Insert an ``uploading`` job, or return the job an earlier request with the same
        idempotency key created (``created`` False).

        Raises:
            IdempotencyMismatch: the key was used for a different request.
        """
        existing = self.find_idempotent(owner, idempotency_key, request_hash)
        if existing is not None:
            return existing, False
        now = self.clock()
        row = JobRow(
            id=job_id,
            owner=owner,
            status=JobStatus.uploading.value,
            stage=JobStage.upload.value,
            params=params,
            views_total=0,
            views_done=0,
            percent=0.0,
            cancel_requested=False,
            attempts=0,
            created_at=now,
            updated_at=now,
            expires_at=now + timedelta(seconds=upload_ttl_seconds),
            input_files=0,
            input_bytes=0,
            timings={},
            version=1,
            log_count=0,
            idempotency_key=idempotency_key,
            request_hash=request_hash,
        )
        try:
            with self.db.write() as session:
                session.add(row)
                session.flush()
                self._log(session, row, "info", "job created", now)
        except IntegrityError:
            # A concurrent request with the same key won the race: answer with its job.
            existing = self.find_idempotent(owner, idempotency_key, request_hash)
            if existing is None:
                raise
            return existing, False
        return row, True

    def find_idempotent(self, owner: str, key: str | None, request_hash: str | None) -> JobRow | None:
        """The live job created with this idempotency key, if any.

        Raises:
            IdempotencyMismatch: the key belongs to a request with another fingerprint.
        """
        if key is None:
            return None
        with self.db.read() as session:
            row = session.execute(
                select(JobRow).where(JobRow.owner == owner, JobRow.idempotency_key == key)
            ).scalar_one_or_none()
        if row is None:
            return None
        if row.request_hash != request_hash:
            raise IdempotencyMismatch(
                f"Idempotency-Key {key!r} was first used for a different request (job {row.id}); "
                "use a new key for a new job",
                job_id=row.id,
            )
        if row.deleted_at is not None:
            raise Conflict(f"Idempotency-Key {key!r} belongs to job {row.id}, which was deleted", job_id=row.id)
        return row

    def add_file(
        self,
        job_id: str,
        owner: str,
        entry: FileEntry,
        *,
        max_files: int,
        max_upload_bytes: int,
        upload_ttl_seconds: float,
        place: Callable[[], None] | None = None,
    ) -> bool:
        """Record an uploaded input file (replacing one at the same path); True when it is new.

        ``place`` (moving the bytes to the job's input) runs while the job's row is locked and only
        once every check passed, so a refused file never replaces an input a commit validated.

        Raises:
            Conflict: the job is not uploading any more.
            InvalidUpload: one file too many.
            PayloadTooLarge: the scene would exceed the byte limit.
        """
        now = self.clock()
        with self.db.write() as session:
            row = self._lock(session, job_id, owner)
            if row.status != JobStatus.uploading:
                raise Conflict(
                    f"job {job_id} is {row.status}: files can only be added while it is uploading", job_id=job_id
                )
            old = session.get(JobFileRow, (job_id, entry.path))
            files = row.input_files + (0 if old else 1)
            total = row.input_bytes - (old.size if old else 0) + entry.size
            if files > max_files:
                raise InvalidUpload(
                    f"{entry.path}: job {job_id} already has {row.input_files} files, the limit is {max_files}",
                    job_id=job_id,
                )
            if total > max_upload_bytes:
                raise PayloadTooLarge(
                    f"{entry.path}: the scene would grow to {total} bytes, above the limit of "
                    f"{max_upload_bytes} bytes per job",
                    job_id=job_id,
                )
            if old is None:
                session.add(
                    JobFileRow(job_id=job_id, path=entry.path, size=entry.size, sha256=entry.sha256, uploaded_at=now)
                )
            else:
                old.size, old.sha256, old.uploaded_at = entry.size, entry.sha256, now
            if place is not None:
                place()
            row.input_files, row.input_bytes = files, total
            row.expires_at = now + timedelta(seconds=upload_ttl_seconds)
            self._touch(row, now)
            return old is None

    def add_files(self, job_id: str, entries: Sequence[FileEntry]) -> None:
        """Record the files of a scene uploaded as one archive (the caller checked the limits)."""
        now = self.clock()
        with self.db.write() as session:
            row = self._lock(session, job_id)
            if row.status != JobStatus.uploading:
                raise Conflict(f"job {job_id} is {row.status}, not uploading", job_id=job_id)
            for entry in entries:
                session.merge(
                    JobFileRow(job_id=job_id, path=entry.path, size=entry.size, sha256=entry.sha256, uploaded_at=now)
                )
            session.flush()
            count, total = session.execute(
                select(func.count(), func.coalesce(func.sum(JobFileRow.size), 0)).where(JobFileRow.job_id == job_id)
            ).one()
            row.input_files, row.input_bytes = int(count), int(total)
            self._touch(row, now)

    def files(self, job_id: str) -> list[JobFileRow]:
        with self.db.read() as session:
            return list(
                session.execute(select(JobFileRow).where(JobFileRow.job_id == job_id).order_by(JobFileRow.path))
                .scalars()
                .all()
            )

    def commit(
        self,
        job_id: str,
        owner: str,
        *,
        views_total: int,
        input_views: int,
        expected_files: Sequence[FileEntry] | None = None,
    ) -> tuple[JobRow, bool]:
        """``uploading -> queued``; a job already past uploading is returned unchanged (False).

        Args:
            expected_files: the files the caller validated; the commit is refused when the job's
                files changed since (a PUT that landed while the scene was being checked).

        Raises:
            Conflict: the job was canceled or failed while uploading, or its files changed.
        """
        now = self.clock()
        with self.db.write() as session:
            row = self._lock(session, job_id, owner)
            if row.status != JobStatus.uploading:
                if row.status in (JobStatus.canceled, JobStatus.failed) and row.committed_at is None:
                    raise Conflict(f"job {job_id} is {row.status} and cannot be committed", job_id=job_id)
                return row, False
            if expected_files is not None:
                current = session.execute(
                    select(JobFileRow.path, JobFileRow.sha256).where(JobFileRow.job_id == job_id)
                ).all()
                if sorted((p, h) for p, h in current) != sorted((e.path, e.sha256) for e in expected_files):
                    raise Conflict(
                        f"job {job_id}: its files changed while the commit checked them; commit again",
                        job_id=job_id,
                    )
            self._move(row, JobStatus.queued, now)
            row.stage = JobStage.queued.value
            row.committed_at = now
            row.expires_at = None
            row.views_total = views_total
            row.input_views = input_views
            self._set_timing(row, upload_seconds=(now - row.created_at).total_seconds())
            self._log(session, row, "info", f"committed: {views_total} views to reconstruct, queued", now)
            return row, True

    def mark_enqueued(self, job_id: str) -> None:
        now = self.clock()
        with self.db.write() as session:
            row = session.get(JobRow, job_id)
            if row is not None:
                row.enqueued_at = now

    # ----------------------------------------------------------------- reads

    def get(self, job_id: str, owner: str | None = None) -> JobRow:
        """The job, for its owner (None: any owner).

        Raises:
            NotFound: no such job, deleted, or another owner's.
        """
        with self.db.read() as session:
            row = session.get(JobRow, job_id)
        if row is None or row.deleted_at is not None or (owner is not None and row.owner != owner):
            raise NotFound(f"job {job_id} not found", job_id=job_id)
        return row

    def list(self, owner: str, status: JobStatus | None, limit: int, offset: int) -> tuple[list[JobRow], int]:
        """A page of the owner's live jobs, newest first, and how many match."""
        where = [JobRow.owner == owner, JobRow.deleted_at.is_(None)]
        if status is not None:
            where.append(JobRow.status == status.value)
        with self.db.read() as session:
            total = session.execute(select(func.count()).select_from(JobRow).where(*where)).scalar_one()
            rows = (
                session.execute(
                    select(JobRow)
                    .where(*where)
                    .order_by(JobRow.created_at.desc(), JobRow.id)
                    .limit(limit)
                    .offset(offset)
                )
                .scalars()
                .all()
            )
        return list(rows), int(total)

    def logs(self, job_id: str, since: int, limit: int) -> list[JobLogRow]:
        with self.db.read() as session:
            return list(
                session.execute(
                    select(JobLogRow)
                    .where(JobLogRow.job_id == job_id, JobLogRow.seq >= since)
                    .order_by(JobLogRow.seq)
                    .limit(limit)
                )
                .scalars()
                .all()
            )

    def artifacts(self, job_id: str) -> list[ArtifactRow]:
        with self.db.read() as session:
            return list(
                session.execute(select(ArtifactRow).where(ArtifactRow.job_id == job_id).order_by(ArtifactRow.name))
                .scalars()
                .all()
            )

    def artifact(self, job_id: str, name: str) -> ArtifactRow | None:
        with self.db.read() as session:
            return session.get(ArtifactRow, (job_id, name))

    def views(self, job_id: str) -> list[JobViewRow]:
        with self.db.read() as session:
            return list(
                session.execute(select(JobViewRow).where(JobViewRow.job_id == job_id).order_by(JobViewRow.view_id))
                .scalars()
                .all()
            )

    def count_owned(self, owner: str) -> int:
        """Jobs of ``owner`` that are not deleted."""
        with self.db.read() as session:
            return int(
                session.execute(
                    select(func.count()).where(JobRow.owner == owner, JobRow.deleted_at.is_(None))
                ).scalar_one()
            )

    def reassign_owner(self, old: str, new: str) -> int:
        """Give every job of ``old`` to ``new`` (``nr2 keys adopt``); returns how many moved.

        Raises:
            Conflict: both owners used the same Idempotency-Key (nothing moved).
        """
        from sqlalchemy import update

        try:
            with self.db.write() as session:
                moved = session.execute(update(JobRow).where(JobRow.owner == old).values(owner=new))
                return int(moved.rowcount or 0)
        except IntegrityError:
            raise Conflict(f"jobs of {old!r} and {new!r} share an Idempotency-Key; nothing was moved") from None

    def counts_by_status(self, owner: str | None = None) -> dict[str, int]:
        """Jobs by status: of ``owner`` alone, or of every owner (None)."""
        query = select(JobRow.status, func.count()).where(JobRow.deleted_at.is_(None))
        if owner is not None:
            query = query.where(JobRow.owner == owner)
        with self.db.read() as session:
            rows = session.execute(query.group_by(JobRow.status)).all()
        counts = {s.value: 0 for s in JobStatus}
        counts.update({status: int(n) for status, n in rows})
        return counts

    def view_seconds_histogram(self, buckets: Sequence[float]) -> tuple[list[int], float, int]:
        """Cumulative counts of measured view times per upper bound, their sum and count."""
        with self.db.read() as session:
            cumulative = [
                int(session.execute(select(func.count()).where(JobViewRow.seconds <= b)).scalar_one()) for b in buckets
            ]
            count, total = session.execute(select(func.count(), func.coalesce(func.sum(JobViewRow.seconds), 0.0))).one()
        return cumulative, float(total), int(count)

    def fusion_seconds_per_view(self, sample: int = 20) -> float | None:
        """Median fusion + metrics + store time per view of the last succeeded jobs (for the ETA)."""
        with self.db.read() as session:
            rows = session.execute(
                select(JobRow.timings, JobRow.views_total)
                .where(JobRow.status == JobStatus.succeeded.value, JobRow.views_total > 0)
                .order_by(JobRow.finished_at.desc())
                .limit(sample)
            ).all()
        per_view = sorted(
            sum(float((t or {}).get(k) or 0.0) for k in ("fusion_seconds", "metrics_seconds", "store_seconds")) / n
            for t, n in rows
        )
        return per_view[len(per_view) // 2] if per_view else None

    def cancel_requested(self, job_id: str) -> bool:
        """True when the job was canceled or deleted (or is gone)."""
        with self.db.read() as session:
            row = session.get(JobRow, job_id)
        return row is None or row.cancel_requested or row.deleted_at is not None

    # ----------------------------------------------------------------- the worker's side

    def claim(self, job_id: str, worker: str, *, max_attempts: int, stale_after_seconds: float) -> Claim:
        """Take the job for ``worker``: the status guard that makes a delivered task safe to run twice.

        A queued job is claimed. A running job is claimed only when its heartbeat is stale (its
        worker died; the broker redelivered it); with a fresh heartbeat the answer is ``busy``. Each
        claim counts one attempt; a job started ``max_attempts`` times fails instead.
        """
        now = self.clock()
        with self.db.write() as session:
            row = session.execute(select(JobRow).where(JobRow.id == job_id).with_for_update()).scalar_one_or_none()
            if row is None or row.deleted_at is not None:
                return Claim(ClaimOutcome.gone, row)
            status = JobStatus(row.status)
            if status.terminal:
                return Claim(ClaimOutcome.finished, row)
            if status == JobStatus.uploading:
                return Claim(ClaimOutcome.not_ready, row)
            if status == JobStatus.running:
                fresh = row.heartbeat_at is not None and now - row.heartbeat_at < timedelta(seconds=stale_after_seconds)
                if fresh and row.worker != worker:
                    return Claim(ClaimOutcome.busy, row)
            if row.cancel_requested:
                self._move(row, JobStatus.canceled, now)
                row.stage = JobStage.done.value
                self._log(session, row, "info", "canceled before a worker started it", now)
                return Claim(ClaimOutcome.finished, row)
            if row.attempts >= max_attempts:
                self._fail_exhausted(session, row, now, max_attempts)
                return Claim(ClaimOutcome.finished, row)
            if status == JobStatus.running:
                self._log(
                    session,
                    row,
                    "warning",
                    f"worker {row.worker} stopped answering (last heartbeat {row.heartbeat_at:%Y-%m-%d %H:%M:%S} "
                    f"UTC, {row.views_done} of {row.views_total} views stored); resuming",
                    now,
                )
            self._move(row, JobStatus.running, now)
            row.attempts += 1
            row.worker = worker
            row.heartbeat_at = now
            row.stage = JobStage.prepare.value
            if row.started_at is None:
                row.started_at = now
                if row.committed_at is not None:
                    self._set_timing(row, queued_seconds=(now - row.committed_at).total_seconds())
            self._log(session, row, "info", f"attempt {row.attempts} of {max_attempts} started on {worker}", now)
            return Claim(ClaimOutcome.claimed, row, row.attempts)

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

    def _own(self, session: Session, job_id: str, worker: str) -> JobRow:
        row = session.execute(select(JobRow).where(JobRow.id == job_id).with_for_update()).scalar_one_or_none()
        if row is None or row.status != JobStatus.running or row.worker != worker:
            raise LostClaim(f"job {job_id} is no longer run by {worker}")
        return row

    def heartbeat(self, job_id: str, worker: str) -> None:
        """Refresh the running job's heartbeat.

        Raises:
            LostClaim: the job is not this worker's any more.
        """
        now = self.clock()
        with self.db.write() as session:
            row = self._own(session, job_id, worker)
            row.heartbeat_at = now

    def set_stage(
        self,
        job_id: str,
        worker: str,
        stage: JobStage,
        fraction: float = 0.0,
        message: str | None = None,
        **timings: float | None,
    ) -> JobRow:
        """Enter (or advance within) a stage; the percent only ever grows."""
        now = self.clock()
        with self.db.write() as session:
            row = self._own(session, job_id, worker)
            lo, hi = STAGE_PERCENT[stage]
            row.stage = stage.value
            row.percent = round(max(row.percent, lo + (hi - lo) * min(max(fraction, 0.0), 1.0)), 2)
            row.heartbeat_at = now
            self._set_timing(row, **timings)
            self._touch(row, now)
            if message:
                self._log(session, row, "warning" if message.startswith("warning:") else "info", message, now)
            return row

    def set_sfm(
        self, job_id: str, worker: str, sfm: dict[str, Any], fraction: float, message: str | None = None
    ) -> JobRow:
        """Structure-from-motion progress (``api_schemas.jobs.SfmStatus`` as a dict) in stage ``sfm``.

        Kept under the key ``sfm`` of the job's JSON ``timings`` column, beside the stage durations, so
        no schema migration is needed; :func:`service.jobs.job_view` reads it back as ``Job.sfm``.
        """
        now = self.clock()
        with self.db.write() as session:
            row = self._own(session, job_id, worker)
            lo, hi = STAGE_PERCENT[JobStage.sfm]
            row.stage = JobStage.sfm.value
            row.percent = round(max(row.percent, lo + (hi - lo) * min(max(fraction, 0.0), 1.0)), 2)
            row.heartbeat_at = now
            row.timings = {**(row.timings or {}), "sfm": sfm}
            self._touch(row, now)
            if message:
                self._log(session, row, "info", message, now)
            return row

    def set_views_total(self, job_id: str, worker: str, views_total: int) -> None:
        now = self.clock()
        with self.db.write() as session:
            row = self._own(session, job_id, worker)
            if row.views_total != views_total:
                row.views_total = views_total
                self._touch(row, now)

    def record_view(
        self,
        job_id: str,
        worker: str,
        *,
        view_id: int,
        seconds: float,
        attempt: int,
        artifacts: Sequence[ArtifactEntry],
        message: str | None = None,
    ) -> JobRow:
        """A view's depth and confidence are stored: record them, the view time and the progress."""
        now = self.clock()
        with self.db.write() as session:
            row = self._own(session, job_id, worker)
            for entry in artifacts:
                self._put_artifact(session, job_id, entry, attempt, now)
            if session.get(JobViewRow, (job_id, view_id)) is None:
                session.add(
                    JobViewRow(job_id=job_id, view_id=view_id, seconds=seconds, attempt=attempt, finished_at=now)
                )
            session.flush()
            done = session.execute(select(func.count()).where(JobViewRow.job_id == job_id)).scalar_one()
            row.views_done = max(row.views_done, int(done))
            lo, hi = STAGE_PERCENT[JobStage.depth]
            fraction = row.views_done / row.views_total if row.views_total else 0.0
            row.stage = JobStage.depth.value
            row.percent = round(max(row.percent, lo + (hi - lo) * min(fraction, 1.0)), 2)
            row.heartbeat_at = now
            mean = session.execute(select(func.avg(JobViewRow.seconds)).where(JobViewRow.job_id == job_id)).scalar_one()
            self._set_timing(row, mean_view_seconds=float(mean) if mean is not None else None)
            self._touch(row, now)
            if message:
                self._log(session, row, "info", message, now)
            return row

    def _put_artifact(self, session: Session, job_id: str, entry: ArtifactEntry, attempt: int, now: datetime) -> None:
        session.merge(
            ArtifactRow(
                job_id=job_id,
                name=entry.name,
                kind=entry.kind,
                view_id=entry.view_id,
                key=entry.key,
                size=entry.size,
                sha256=entry.sha256,
                attempt=attempt,
                created_at=now,
            )
        )

    def add_artifacts(self, job_id: str, worker: str, entries: Sequence[ArtifactEntry], attempt: int) -> None:
        now = self.clock()
        with self.db.write() as session:
            self._own(session, job_id, worker)
            for entry in entries:
                self._put_artifact(session, job_id, entry, attempt, now)

    def finish(
        self,
        job_id: str,
        worker: str,
        status: JobStatus,
        *,
        retention_seconds: float,
        error: str | None = None,
        message: str | None = None,
        **timings: float | None,
    ) -> JobRow:
        """``running -> succeeded | failed | canceled``; the job expires ``retention_seconds`` later."""
        if not status.terminal:
            raise ValueError(f"finish needs a terminal status, got {status}")
        now = self.clock()
        with self.db.write() as session:
            row = self._own(session, job_id, worker)
            self._move(row, status, now)
            row.stage = JobStage.done.value
            row.error = public_text(error) if error is not None else None
            if status == JobStatus.succeeded:
                row.percent = 100.0
            self._set_timing(row, **timings)
            self._finish_expiry(row, now, retention_seconds)
            level = "info" if status != JobStatus.failed else "error"
            self._log(session, row, level, message or (f"{status}: {error}" if error else str(status)), now)
            return row

    def release(self, job_id: str, worker: str, reason: str) -> JobRow:
        """``running -> queued`` by the worker itself (shutting down): not a failed attempt."""
        now = self.clock()
        with self.db.write() as session:
            row = self._own(session, job_id, worker)
            self._move(row, JobStatus.queued, now)
            row.stage = JobStage.queued.value
            row.attempts = max(row.attempts - 1, 0)
            row.worker = None
            row.heartbeat_at = None
            row.enqueued_at = None
            self._log(session, row, "info", f"handed back to the queue: {reason}", now)
            return row

    def log(self, job_id: str, level: str, message: str) -> None:
        """Append a line to the job's log (no state change)."""
        now = self.clock()
        with self.db.write() as session:
            row = session.execute(select(JobRow).where(JobRow.id == job_id).with_for_update()).scalar_one_or_none()
            if row is None:
                return
            self._log(session, row, level, message, now)
            self._touch(row, now)

    # ----------------------------------------------------------------- the user's side

    def request_cancel(self, job_id: str, owner: str, *, retention_seconds: float) -> JobRow:
        """Cancel: at once when uploading or queued; a running job gets a flag its worker reads
        between views.

        Raises:
            Conflict: the job already succeeded, failed or was canceled.
        """
        now = self.clock()
        with self.db.write() as session:
            row = self._lock(session, job_id, owner)
            status = JobStatus(row.status)
            if status.terminal:
                raise Conflict(f"job {job_id} is already {status}; there is nothing to cancel", job_id=job_id)
            row.cancel_requested = True
            if status in (JobStatus.uploading, JobStatus.queued):
                self._move(row, JobStatus.canceled, now)
                row.stage = JobStage.done.value
                self._finish_expiry(row, now, retention_seconds)
                self._log(session, row, "info", f"canceled while {status}", now)
            else:
                self._touch(row, now)
                self._log(session, row, "info", "cancel requested; the worker stops after the current view", now)
            return row

    def mark_deleted(self, job_id: str, owner: str) -> JobRow:
        """Hide the job from its owner at once; a running job is also asked to stop. The retention
        sweep removes its files and rows (right away unless a worker still runs it)."""
        now = self.clock()
        with self.db.write() as session:
            row = self._lock(session, job_id, owner)
            row.deleted_at = now
            row.cancel_requested = True
            row.expires_at = now
            self._touch(row, now)
            self._log(session, row, "info", "deleted by its owner", now)
            return row

    # ----------------------------------------------------------------- reconciliation and retention

    def stalled(self, stale_after_seconds: float) -> list[str]:
        """Running jobs whose heartbeat is older than the limit."""
        limit = self.clock() - timedelta(seconds=stale_after_seconds)
        with self.db.read() as session:
            return list(
                session.execute(
                    select(JobRow.id).where(
                        JobRow.status == JobStatus.running.value,
                        JobRow.heartbeat_at < limit,
                    )
                )
                .scalars()
                .all()
            )

    def unenqueued(self, older_than_seconds: float = 0.0) -> list[str]:
        """Queued jobs never handed to the queue (the enqueue after the commit failed)."""
        limit = self.clock() - timedelta(seconds=older_than_seconds)
        with self.db.read() as session:
            return list(
                session.execute(
                    select(JobRow.id).where(
                        JobRow.status == JobStatus.queued.value,
                        JobRow.enqueued_at.is_(None),
                        JobRow.deleted_at.is_(None),
                        JobRow.committed_at <= limit,
                    )
                )
                .scalars()
                .all()
            )

    def queued(self) -> list[str]:
        """Every queued job, oldest commit first."""
        with self.db.read() as session:
            return list(
                session.execute(
                    select(JobRow.id)
                    .where(JobRow.status == JobStatus.queued.value, JobRow.deleted_at.is_(None))
                    .order_by(JobRow.committed_at)
                )
                .scalars()
                .all()
            )

    def requeue_stalled(self, job_id: str, *, stale_after_seconds: float, max_attempts: int) -> JobStatus | None:
        """``running -> queued`` for a job whose worker stopped answering (or ``failed`` when it has
        used its attempts); None when the job is no longer stalled."""
        now = self.clock()
        with self.db.write() as session:
            row = session.execute(select(JobRow).where(JobRow.id == job_id).with_for_update()).scalar_one_or_none()
            if row is None or row.status != JobStatus.running or row.heartbeat_at is None:
                return None
            if now - row.heartbeat_at < timedelta(seconds=stale_after_seconds):
                return None
            if row.attempts >= max_attempts:
                self._fail_exhausted(session, row, now, max_attempts)
                return JobStatus.failed
            self._log(
                session,
                row,
                "warning",
                f"worker {row.worker} stopped answering during {row.stage} "
                f"({row.views_done} of {row.views_total} views stored); re-queued",
                now,
            )
            self._move(row, JobStatus.queued, now)
            row.stage = JobStage.queued.value
            row.worker = None
            row.heartbeat_at = None
            row.enqueued_at = None
            return JobStatus.queued

    def expired(self, now: datetime | None = None) -> list[JobRow]:
        """Jobs to remove: past their expiry, and not being run by a worker."""
        now = now or self.clock()
        with self.db.read() as session:
            return list(
                session.execute(
                    select(JobRow).where(
                        JobRow.expires_at.is_not(None),
                        JobRow.expires_at <= now,
                        JobRow.status != JobStatus.running.value,
                    )
                )
                .scalars()
                .all()
            )

    def ended_without_result(self, before: datetime, after: datetime) -> list[str]:
        """Ids of canceled or failed jobs with input files that ended between ``after`` and
        ``before`` (whose input the cleanup frees ahead of the rest of the job)."""
        with self.db.read() as session:
            return list(
                session.execute(
                    select(JobRow.id).where(
                        JobRow.status.in_([JobStatus.canceled.value, JobStatus.failed.value]),
                        JobRow.finished_at.is_not(None),
                        JobRow.finished_at <= before,
                        JobRow.finished_at > after,
                        JobRow.input_files > 0,
                    )
                )
                .scalars()
                .all()
            )

    def expire_uploading(self, job_id: str, now: datetime | None = None) -> bool:
        """``uploading -> failed`` for an abandoned upload about to be removed; False if it moved on."""
        now = now or self.clock()
        with self.db.write() as session:
            row = session.execute(select(JobRow).where(JobRow.id == job_id).with_for_update()).scalar_one_or_none()
            if row is None or row.status != JobStatus.uploading:
                return False
            if row.expires_at is not None and row.expires_at > now:
                return False
            self._move(row, JobStatus.failed, now)
            row.error = "the upload was abandoned (no file for longer than the upload time limit)"
            row.finished_at = now
            return True

    def purge(self, job_id: str) -> None:
        """Delete the job's rows (its files must be gone from the storage first)."""
        with self.db.write() as session:
            for table in (JobLogRow, JobViewRow, ArtifactRow, JobFileRow):
                session.execute(delete(table).where(table.job_id == job_id))
            session.execute(delete(JobRow).where(JobRow.id == job_id))

    def exists(self, job_id: str) -> bool:
        with self.db.read() as session:
            return session.get(JobRow, job_id) is not None
