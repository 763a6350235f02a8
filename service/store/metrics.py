"""Aggregates for ``/metrics`` and the ETA of running jobs."""

from __future__ import annotations

from collections.abc import Sequence

from sqlalchemy import func, select

from api_schemas.jobs import JobStatus
from service.store.tables import JobRow, JobViewRow
from service.store.transitions import StoreBase


class JobMetrics(StoreBase):
    """Counts and timings over all jobs."""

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
