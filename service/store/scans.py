"""The reconciler's and the retention sweep's scans: stalled, unenqueued and expired jobs, and the
writes that follow (re-queue, abandon, purge)."""

from __future__ import annotations

from datetime import datetime, timedelta

from sqlalchemy import delete, select

from api_schemas.jobs import JobStage, JobStatus
from service.store.tables import ArtifactRow, JobFileRow, JobLogRow, JobRow, JobViewRow
from service.store.transitions import StoreBase


class ReconcilerScans(StoreBase):
    """What ``service.reconcile`` asks and changes."""

    def _job_ids(self, query) -> list[str]:
        """The job ids a ``select(JobRow.id)`` query gives."""
        with self.db.read() as session:
            return list(session.execute(query).scalars().all())

    def stalled(self, stale_after_seconds: float) -> list[str]:
        """Running jobs whose heartbeat is older than the limit."""
        limit = self.clock() - timedelta(seconds=stale_after_seconds)
        return self._job_ids(
            select(JobRow.id).where(JobRow.status == JobStatus.running.value, JobRow.heartbeat_at < limit)
        )

    def unenqueued(self, older_than_seconds: float = 0.0) -> list[str]:
        """Queued jobs never handed to the queue (the enqueue after the commit failed)."""
        limit = self.clock() - timedelta(seconds=older_than_seconds)
        return self._job_ids(
            select(JobRow.id).where(
                JobRow.status == JobStatus.queued.value,
                JobRow.enqueued_at.is_(None),
                JobRow.deleted_at.is_(None),
                JobRow.committed_at <= limit,
            )
        )

    def queued(self) -> list[str]:
        """Every queued job, oldest commit first."""
        return self._job_ids(
            select(JobRow.id)
            .where(JobRow.status == JobStatus.queued.value, JobRow.deleted_at.is_(None))
            .order_by(JobRow.committed_at)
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
        return self._job_ids(
            select(JobRow.id).where(
                JobRow.status.in_([JobStatus.canceled.value, JobStatus.failed.value]),
                JobRow.finished_at.is_not(None),
                JobRow.finished_at <= before,
                JobRow.finished_at > after,
                JobRow.input_files > 0,
            )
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
