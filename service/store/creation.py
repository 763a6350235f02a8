"""The API's writes: create a job, record its uploaded files, commit it, cancel or delete it, and
``nr2 keys adopt``'s change of owner."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

from sqlalchemy import func, select, update
from sqlalchemy.exc import IntegrityError

from api_schemas.jobs import JobStage, JobStatus
from service.errors import Conflict, IdempotencyMismatch, InvalidUpload, PayloadTooLarge
from service.store.tables import JobFileRow, JobRow
from service.store.transitions import StoreBase


@dataclass(frozen=True)
class FileEntry:
    """An input file stored at ``jobs/{job_id}/input/{path}``."""

    path: str
    size: int
    sha256: str


class JobCreation(StoreBase):
    """Creation, uploads, commit, cancel and delete (the API), owner changes (the CLI)."""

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

    def reassign_owner(self, old: str, new: str) -> int:
        """Give every job of ``old`` to ``new`` (``nr2 keys adopt``); returns how many moved.

        Raises:
            Conflict: both owners used the same Idempotency-Key (nothing moved).
        """
        try:
            with self.db.write() as session:
                moved = session.execute(update(JobRow).where(JobRow.owner == old).values(owner=new))
                return int(moved.rowcount or 0)
        except IntegrityError:
            raise Conflict(f"jobs of {old!r} and {new!r} share an Idempotency-Key; nothing was moved") from None
