"""Reads of jobs and what belongs to them, for the API, the CLI and the worker."""

from __future__ import annotations

from sqlalchemy import func, select

from api_schemas.jobs import JobStatus
from service.errors import NotFound
from service.store.tables import ArtifactRow, JobFileRow, JobLogRow, JobRow, JobViewRow
from service.store.transitions import StoreBase


class JobQueries(StoreBase):
    """Reads: no writes here."""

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

    def files(self, job_id: str) -> list[JobFileRow]:
        with self.db.read() as session:
            return list(
                session.execute(select(JobFileRow).where(JobFileRow.job_id == job_id).order_by(JobFileRow.path))
                .scalars()
                .all()
            )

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

    def cancel_requested(self, job_id: str) -> bool:
        """True when the job was canceled or deleted (or is gone)."""
        with self.db.read() as session:
            row = session.get(JobRow, job_id)
        return row is None or row.cancel_requested or row.deleted_at is not None

    def exists(self, job_id: str) -> bool:
        with self.db.read() as session:
            return session.get(JobRow, job_id) is not None
