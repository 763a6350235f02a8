"""The parts one service process is made of, built from its settings (never at import time)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from service.errors import ServiceConfigError
from service.queues import CeleryQueue, JobQueue, celery_app
from service.settings import QueueKind, Settings
from service.storage import ObjectStorage
from service.store.db import Database
from service.store.jobstore import JobStore
from service.store.keystore import KeyStore
from service.upload_slots import UploadSlots

QueueFactory = Callable[[Settings, JobStore, ObjectStorage], JobQueue]
"""Builds a queue on the process's store and storage: ``worker.inprocess.inprocess_executor``, the
in-process executor, which ``nr2 serve`` hands to the API (this package does not import ``worker``)."""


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


def connect(settings: Settings) -> tuple[Database, JobStore, ObjectStorage]:
    """The database the settings name (migrated when ``auto_migrate``), its job store and the object
    storage: what the API and every worker process open."""
    db = Database(settings.resolved_database_url)
    if settings.auto_migrate:
        db.migrate()
    return db, JobStore(db), ObjectStorage.from_settings(settings)


def build_services(settings: Settings, queue: JobQueue | None = None, executor: QueueFactory | None = None) -> Services:
    """Connect everything ``settings`` names; the queue defaults to the kind the settings choose.

    Args:
        settings: the settings.
        queue: a queue to use instead (tests pass a fake one).
        executor: builds the in-process executor when the settings choose ``inprocess``.

    Raises:
        ServiceConfigError: ``inprocess`` chosen and no ``executor`` given.
    """
    db, store, storage = connect(settings)
    if queue is None:
        queue = make_queue(settings, store, storage, executor)
    return Services(
        settings=settings,
        db=db,
        store=store,
        keys=KeyStore(db),
        storage=storage,
        queue=queue,
        upload_slots=UploadSlots(settings.max_uploads_per_key),
    )


def make_queue(
    settings: Settings, store: JobStore, storage: ObjectStorage, executor: QueueFactory | None = None
) -> JobQueue:
    """The queue the settings choose.

    Raises:
        ServiceConfigError: ``inprocess`` chosen and no ``executor`` given.
    """
    if settings.queue == QueueKind.celery:
        return CeleryQueue(celery_app(settings), settings.celery_queue, settings.broker_url)
    if executor is None:
        raise ServiceConfigError(
            "NR2_QUEUE=inprocess runs jobs inside the API process, and this API was built without the "
            "worker's in-process executor (worker.inprocess.inprocess_executor; nr2 serve passes it). "
            "Set NR2_QUEUE=celery to send jobs to Celery workers instead."
        )
    return executor(settings, store, storage)
