"""The Celery side: ``nr2.run_job(job_id)`` over Redis, configured for long jobs.

``celery -A worker.celery_app worker`` (or ``nr2 worker``) runs it. The module-level ``app`` reads
its configuration from the ``NR2_*`` settings on first use, not at import. The worker context
(database, storage, engine) is built lazily in each worker process, after the prefork, so neither
a database connection nor CUDA crosses a fork.

Configuration (docs/SERVICE.md, "How jobs run"): late acknowledgement and reject-on-worker-lost, so a job whose
worker process died is delivered again (the claim resumes it, counting attempts); prefetch 1;
Redis visibility timeout above the longest job; JSON only; no result backend (the job store is
the truth).
"""

from __future__ import annotations

import os
from typing import Any

from celery import Celery, signals

from service.context import connect
from service.queues import TASK_NAME, celery_app
from service.settings import Settings, get_settings
from service.store.jobstore import ClaimOutcome
from worker.context import build_worker_context
from worker.pipeline import WorkerContext, run_job

_context: tuple[int, WorkerContext] | None = None


def worker_context(settings: Settings) -> WorkerContext:
    """This process's worker context (rebuilt in a forked child, which runs one job at a time)."""
    global _context
    if _context is None or _context[0] != os.getpid():
        _, store, storage = connect(settings)
        _context = (os.getpid(), build_worker_context(settings, store, storage, jobs_at_once=1))
    return _context[1]


def make_celery(settings: Settings | None = None) -> Celery:
    """The nr2 Celery app with the ``nr2.run_job`` task; ``settings`` None reads them on first use."""
    celery = celery_app(settings)

    @celery.task(name=TASK_NAME, bind=True, acks_late=True, reject_on_worker_lost=True, max_retries=None, shared=False)
    def run_job_task(self: Any, job_id: str) -> str:
        """Run one job by id; a job another live worker holds is retried after the stale time."""
        ctx = worker_context(settings if settings is not None else get_settings())
        outcome = run_job(job_id, ctx)
        if outcome == ClaimOutcome.busy:
            raise self.retry(countdown=ctx.settings.stale_after_seconds)
        return str(outcome)

    return celery


@signals.setup_logging.connect
def _setup_logging(**_: Any) -> None:
    """JSON logs in the worker too (Celery would install its own handlers otherwise)."""
    from service.logs import configure_logging

    settings = get_settings()
    configure_logging(settings.log_level, settings.log_json)


_liveness: list[Any] = []


@signals.worker_ready.connect
def _start_liveness(sender: Any = None, **_: Any) -> None:
    """The main process of a worker says it is alive and reconciles (``worker.liveness``)."""
    from worker.liveness import WorkerLiveness

    hostname = getattr(sender, "hostname", None) or f"pid-{os.getpid()}"
    thread = WorkerLiveness(get_settings(), hostname)
    thread.start()
    _liveness.append(thread)


@signals.worker_shutdown.connect
def _stop_liveness(**_: Any) -> None:
    while _liveness:
        _liveness.pop().stop()


app = make_celery()
"""For ``celery -A worker.celery_app worker``; configured from the environment on first use."""
