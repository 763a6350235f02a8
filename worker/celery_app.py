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
from collections.abc import Callable, Iterator, Mapping
from typing import Any

from celery import Celery, signals

from service.queues import TASK_NAME
from service.settings import Settings, get_settings
from service.store.jobstore import ClaimOutcome
from worker.pipeline import WorkerContext, run_job


def celery_config(settings: Settings) -> dict[str, Any]:
    """Celery settings for the nr2 worker."""
    config: dict[str, Any] = {
        "broker_url": settings.broker_url,
        "broker_connection_retry_on_startup": True,
        "broker_transport_options": {"visibility_timeout": settings.visibility_timeout_seconds},
        "task_serializer": "json",
        "accept_content": ["json"],
        "result_serializer": "json",
        "result_accept_content": ["json"],
        "result_backend": None,
        "task_ignore_result": True,
        "task_acks_late": True,
        "task_reject_on_worker_lost": True,
        "task_default_queue": settings.celery_queue,
        "task_routes": {TASK_NAME: {"queue": settings.celery_queue}},
        "worker_prefetch_multiplier": 1,
        "worker_concurrency": 1,
        "worker_hijack_root_logger": False,
        "worker_send_task_events": False,
        "enable_utc": True,
    }
    if settings.worker_max_tasks_per_child is not None:
        config["worker_max_tasks_per_child"] = settings.worker_max_tasks_per_child
    if settings.worker_max_memory_per_child_kib is not None:
        config["worker_max_memory_per_child"] = settings.worker_max_memory_per_child_kib
    return config


class _LazyConfig(Mapping[str, Any]):
    """Celery configuration computed from the settings the first time Celery reads it."""

    def __init__(self, settings: Callable[[], Settings]) -> None:
        self._settings = settings
        self._values: dict[str, Any] | None = None

    def _load(self) -> dict[str, Any]:
        if self._values is None:
            self._values = celery_config(self._settings())
        return self._values

    def __getitem__(self, key: str) -> Any:
        return self._load()[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._load())

    def __len__(self) -> int:
        return len(self._load())


_context: tuple[int, WorkerContext] | None = None


def worker_context(settings: Settings) -> WorkerContext:
    """This process's worker context (rebuilt in a forked child)."""
    global _context
    if _context is None or _context[0] != os.getpid():
        from service.storage import ObjectStorage
        from service.store.db import Database
        from service.store.jobstore import JobStore
        from worker.engine import Engine

        db = Database(settings.resolved_database_url)
        if settings.auto_migrate:
            db.migrate()
        _context = (
            os.getpid(),
            WorkerContext(
                settings=settings,
                store=JobStore(db),
                storage=ObjectStorage.from_settings(settings),
                engine=Engine(settings.checkpoint, settings.device, threads=settings.torch_threads),
            ),
        )
    return _context[1]


def make_celery(settings: Settings | None = None) -> Celery:
    """A Celery app with the ``nr2.run_job`` task; ``settings`` None reads them on first use."""
    source: Callable[[], Settings] = (lambda: settings) if settings is not None else get_settings  # type: ignore[assignment,return-value]
    celery = Celery("nr2", set_as_current=False)
    celery.config_from_object(_LazyConfig(source))

    @celery.task(name=TASK_NAME, bind=True, acks_late=True, reject_on_worker_lost=True, max_retries=None, shared=False)
    def run_job_task(self: Any, job_id: str) -> str:
        """Run one job by id; a job another live worker holds is retried after the stale time."""
        ctx = worker_context(source())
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
