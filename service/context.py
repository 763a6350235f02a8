"""The parts one service process is made of, built from its settings (never at import time)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from service.queues import CeleryQueue, InProcessQueue, JobQueue
from service.settings import QueueKind, Settings
from service.storage import ObjectStorage
from service.store.db import Database
from service.store.jobstore import JobStore
from service.store.keystore import KeyStore
from service.upload_slots import UploadSlots

if TYPE_CHECKING:
    from worker.engine import Engine


@dataclass
class Services:
    """Database, stores, object storage and queue of one process."""

    settings: Settings
    db: Database
    store: JobStore
    keys: KeyStore
    storage: ObjectStorage
    queue: JobQueue
    closed: bool = field(default=False)
    upload_slots: UploadSlots = field(default_factory=lambda: UploadSlots(4))

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self.queue.close()
        self.db.dispose()


def build_services(settings: Settings, queue: JobQueue | None = None, engine: Engine | None = None) -> Services:
    """Connect everything ``settings`` names; the queue defaults to the kind the settings choose.

    Args:
        settings: the settings.
        queue: a queue to use instead (tests pass a ``FakeQueue``).
        engine: the engine of the in-process executor (default: the checkpoint of the settings).
    """
    db = Database(settings.resolved_database_url)
    if settings.auto_migrate:
        db.migrate()
    store = JobStore(db)
    storage = ObjectStorage.from_settings(settings)
    if queue is None:
        queue = make_queue(settings, store, storage, engine)
    return Services(
        settings=settings,
        db=db,
        store=store,
        keys=KeyStore(db),
        storage=storage,
        queue=queue,
        upload_slots=UploadSlots(settings.max_uploads_per_key),
    )


def make_queue(settings: Settings, store: JobStore, storage: ObjectStorage, engine: Engine | None) -> JobQueue:
    """The queue the settings choose."""
    if settings.queue == QueueKind.celery:
        from worker.celery_app import make_celery

        return CeleryQueue(make_celery(settings), settings.celery_queue, settings.broker_url)
    from worker.engine import Engine, threads_per_job
    from worker.pipeline import WorkerContext, make_runner

    context = WorkerContext(
        settings=settings,
        store=store,
        storage=storage,
        engine=engine
        or Engine(
            settings.checkpoint,
            settings.device,
            threads=threads_per_job(settings.torch_threads, settings.inprocess_workers),
        ),
    )
    return InProcessQueue(make_runner(lambda: context), workers=settings.inprocess_workers)
