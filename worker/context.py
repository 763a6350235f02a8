"""The worker context of one process, built the same way for a Celery child and for the in-process
executor: one thread policy (:func:`worker.engine.threads_per_job`)."""

from __future__ import annotations

from service.settings import Settings
from service.storage import ObjectStorage
from service.store.jobstore import JobStore
from worker.engine import Engine, threads_per_job
from worker.pipeline import WorkerContext


def build_worker_context(
    settings: Settings,
    store: JobStore,
    storage: ObjectStorage,
    *,
    jobs_at_once: int,
    engine: Engine | None = None,
) -> WorkerContext:
    """The context of a process that runs ``jobs_at_once`` jobs in parallel.

    Args:
        settings: the settings (``checkpoint``, ``device``, ``torch_threads``).
        store, storage: the process's job store and object storage.
        jobs_at_once: parallel jobs in this process (the CPU threads are shared out among them
            unless ``torch_threads`` is set; a Celery child runs one job, and ``nr2 worker`` shares
            the cores among its children through ``torch_threads``).
        engine: a ready engine (tests); default: the settings' checkpoint on the settings' device.
    """
    if engine is None:
        threads = threads_per_job(settings.torch_threads, jobs_at_once)
        engine = Engine(settings.checkpoint, settings.device, threads=threads)
    return WorkerContext(settings=settings, store=store, storage=storage, engine=engine)
