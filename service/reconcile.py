"""Keeping the queue and the storage in line with the job store (the truth), and retention.

- :func:`reconcile`: a running job whose heartbeat went stale goes back to ``queued`` (or fails after
  its attempts) and is enqueued again; a queued job that never reached the queue is enqueued.
- :func:`cleanup`: jobs past their expiry (finished ones after the retention time, abandoned
  uploads after the upload time limit, deleted ones at once) lose their objects, then their rows;
  the input of a canceled or failed job goes ``input_retention_seconds`` after it ended (its log
  and status stay for the retention time); objects of jobs the store does not know and stale
  scratch folders are removed too.
- :class:`Maintenance`: a thread of the API process that runs both periodically.
"""

from __future__ import annotations

import logging
import shutil
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime, timedelta

from api_schemas.jobs import JobStatus
from service.context import Services
from service.jobs import enqueue, purge_job
from service.storage import input_prefix, job_prefix
from service.store.jobstore import utcnow

log = logging.getLogger(__name__)

INPUT_SWEEP_WINDOW_SECONDS = 3600.0
"""The cleanup frees the input of canceled and failed jobs whose input time ran out within this."""


@dataclass
class ReconcileReport:
    requeued: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    enqueued: list[str] = field(default_factory=list)


@dataclass
class CleanupReport:
    removed: list[str] = field(default_factory=list)
    abandoned_uploads: list[str] = field(default_factory=list)
    orphans: list[str] = field(default_factory=list)
    freed_inputs: list[str] = field(default_factory=list)
    scratch: int = 0


def reconcile(services: Services, *, all_queued: bool = False) -> ReconcileReport:
    """Requeue stalled jobs and enqueue queued jobs the queue never got.

    Args:
        all_queued: enqueue every queued job (the in-process queue starts empty after a restart).
    """
    settings = services.settings
    report = ReconcileReport()
    for job_id in services.store.stalled(settings.stale_after_seconds):
        status = services.store.requeue_stalled(
            job_id, stale_after_seconds=settings.stale_after_seconds, max_attempts=settings.max_attempts
        )
        if status == JobStatus.queued:
            report.requeued.append(job_id)
        elif status == JobStatus.failed:
            report.failed.append(job_id)
    ids = services.store.queued() if all_queued else services.store.unenqueued()
    for job_id in ids:
        if enqueue(services, job_id):
            report.enqueued.append(job_id)
    if report.requeued or report.failed or report.enqueued:
        log.info(
            "reconciled: %d re-queued, %d failed after their attempts, %d enqueued",
            len(report.requeued),
            len(report.failed),
            len(report.enqueued),
        )
    return report


def cleanup(services: Services, now: datetime | None = None) -> CleanupReport:
    """Remove expired jobs (objects first, then rows), orphaned objects and stale scratch space."""
    report = CleanupReport()
    store = services.store
    for row in store.expired(now):
        if row.status == JobStatus.uploading:
            if not store.expire_uploading(row.id, now):
                continue
            report.abandoned_uploads.append(row.id)
        purge_job(services, row.id)
        report.removed.append(row.id)
    # Only jobs whose input time ran out lately are looked at (one listing each per sweep); one the
    # sweeps missed (the API was down) keeps its input until the job's own expiry.
    before = (now or utcnow()) - timedelta(seconds=services.settings.input_retention_seconds)
    window = timedelta(seconds=max(INPUT_SWEEP_WINDOW_SECONDS, 4 * services.settings.reconcile_seconds))
    for job_id in store.ended_without_result(before, before - window):
        if services.storage.delete_prefix(input_prefix(job_id)):
            report.freed_inputs.append(job_id)
    for job_id in services.storage.list_job_ids():
        if not store.exists(job_id):
            services.storage.delete_prefix(job_prefix(job_id))
            report.orphans.append(job_id)
    incoming = services.settings.resolved_work_dir / "incoming"
    if incoming.is_dir():
        limit = time.time() - services.settings.upload_ttl_seconds
        for entry in incoming.iterdir():
            if entry.stat().st_mtime < limit:
                shutil.rmtree(entry, ignore_errors=True)
                report.scratch += 1
    if report.removed or report.orphans or report.freed_inputs:
        log.info(
            "cleanup: removed %d jobs (%d abandoned uploads), %d orphaned object folders, "
            "the input of %d canceled or failed jobs",
            len(report.removed),
            len(report.abandoned_uploads),
            len(report.orphans),
            len(report.freed_inputs),
        )
    return report


class Maintenance(threading.Thread):
    """Runs :func:`reconcile` and :func:`cleanup` every ``reconcile_seconds`` until stopped."""

    def __init__(self, services: Services) -> None:
        super().__init__(name="nr2-maintenance", daemon=True)
        self.services = services
        self.stopped = threading.Event()

    def run(self) -> None:
        while not self.stopped.wait(self.services.settings.reconcile_seconds):
            try:
                reconcile(self.services)
                cleanup(self.services)
            except Exception:  # keep the loop alive through a database or storage outage
                log.exception("maintenance pass failed")

    def stop(self) -> None:
        self.stopped.set()
        self.join(timeout=10)
