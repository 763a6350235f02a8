"""The in-process executor: the worker's pipeline on threads of the API process (the embedded
default, no broker). ``nr2 serve`` hands :func:`inprocess_executor` to the API
(``service.api.app.create_app(executor=...)``), which never imports this package itself."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor

from service.errors import Unavailable
from service.settings import Settings
from service.storage import ObjectStorage
from service.store.jobstore import JobStore
from worker.context import build_worker_context
from worker.pipeline import make_runner

log = logging.getLogger(__name__)

Runner = Callable[[str, threading.Event], object]
"""Runs one job by id; the event is set when the process is shutting down."""


class InProcessQueue:
    """Runs jobs on ``workers`` threads of this process (one job per worker: one model in memory
    each). Delayed jobs wait on timers. Closing sets the stop event: a running job stops after its
    current view and goes back to ``queued``, so the next start resumes it."""

    kind = "inprocess"
    starts_empty = True

    def __init__(self, runner: Runner, workers: int = 1) -> None:
        self.runner = runner
        self.stop = threading.Event()
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="nr2-job")
        self._lock = threading.Lock()
        self._waiting = 0
        self._timers: set[threading.Timer] = set()
        self._futures: set[Future[object]] = set()

    def _run(self, job_id: str) -> object:
        with self._lock:
            self._waiting -= 1
        if self.stop.is_set():
            return None
        try:
            return self.runner(job_id, self.stop)
        except Exception:  # the runner turns job errors into failed jobs; this is a bug guard
            log.exception("in-process job runner crashed", extra={"job_id": job_id})
            return None

    def _submit(self, job_id: str) -> None:
        with self._lock:
            if self.stop.is_set():
                return
            self._waiting += 1
            future = self._pool.submit(self._run, job_id)
            self._futures.add(future)
        future.add_done_callback(self._futures.discard)

    def enqueue(self, job_id: str, delay_seconds: float = 0.0) -> None:
        if self.stop.is_set():
            raise Unavailable("the in-process executor is shutting down")
        if delay_seconds <= 0:
            self._submit(job_id)
            return
        timer = threading.Timer(delay_seconds, lambda: (self._timers.discard(timer), self._submit(job_id)))
        timer.daemon = True
        with self._lock:
            self._timers.add(timer)
        timer.start()

    def length(self) -> int | None:
        with self._lock:
            return self._waiting + len(self._timers)

    def ping(self) -> None:
        if self.stop.is_set():
            raise Unavailable("the in-process executor is shutting down")

    def worker_seen_seconds_ago(self) -> float | None:
        return 0.0

    def idle(self) -> bool:
        """True when no job runs or waits (for tests and graceful shutdown)."""
        with self._lock:
            return not self._futures and not self._timers

    def close(self, wait: bool = True) -> None:
        self.stop.set()
        with self._lock:
            for timer in self._timers:
                timer.cancel()
            self._timers.clear()
        self._pool.shutdown(wait=wait, cancel_futures=True)


def inprocess_executor(settings: Settings, store: JobStore, storage: ObjectStorage) -> InProcessQueue:
    """The in-process executor on the API's store and storage (a ``service.context.QueueFactory``):
    ``inprocess_workers`` threads, one job each, sharing one worker context."""
    context = build_worker_context(settings, store, storage, jobs_at_once=settings.inprocess_workers)
    return InProcessQueue(make_runner(lambda: context), workers=settings.inprocess_workers)
