"""The worker's writes: claim a job (the guard that makes a task safe to run twice), then, only while
it holds the claim, heartbeat, progress, stored views and artifacts, and the end of the job."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta
from enum import StrEnum
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from api_schemas.jobs import STAGE_PERCENT, JobStage, JobStatus
from service.redaction import public_text
from service.store.tables import ArtifactRow, JobRow, JobViewRow
from service.store.transitions import StoreBase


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


class WorkerClaims(StoreBase):
    """Claims and the writes of the worker that holds one."""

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
