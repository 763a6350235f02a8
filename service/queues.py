"""One queue interface, three implementations.

- :class:`CeleryQueue`: Celery over Redis, for workers on any number of machines.
- :class:`InProcessQueue`: a thread pool inside the API process, the embedded default (no broker).
- :class:`FakeQueue`: records job ids; integration tests run them when they choose.

A queue carries job ids only. The job store is the truth: a lost or duplicated message is
harmless, because the worker's claim (``JobStore.claim``) decides whether a delivery runs.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import TYPE_CHECKING, Protocol

from service.errors import Unavailable
from service.settings import redacted_url

if TYPE_CHECKING:
    from celery import Celery

log = logging.getLogger(__name__)

TASK_NAME = "nr2.run_job"

Runner = Callable[[str, threading.Event], object]
"""Runs one job by id; the event is set when the process is shutting down."""


class JobQueue(Protocol):
    """Where committed jobs go."""

    kind: str

    def enqueue(self, job_id: str, delay_seconds: float = 0.0) -> None:
        """Hand a job to the workers (at least once).

        Raises:
            Unavailable: the queue cannot take it now (the job stays queued; the reconciler retries).
        """

    def length(self) -> int | None:
        """Jobs waiting for a worker, when the queue can tell."""

    def ping(self) -> None:
        """Raise unless the queue can take jobs."""

    def worker_seen_seconds_ago(self) -> float | None:
        """Seconds since a worker last said it was alive (0 for workers inside this process);
        None when no worker has ever been seen."""

    def close(self) -> None:
        """Stop taking jobs and let running ones stop at their next view."""


def workers_key(queue_name: str) -> str:
    """The Redis hash where each Celery worker of ``queue_name`` writes the time it was last alive."""
    return f"nr2:workers:{queue_name}"


class FakeQueue:
    """A queue for tests: ``enqueue`` records, :meth:`run_next` / :meth:`drain` run jobs on demand."""

    kind = "fake"

    def __init__(self) -> None:
        self.pending: deque[str] = deque()
        self.enqueued: list[str] = []
        self.broken = False
        self.stop = threading.Event()
        self.worker_seen: float | None = 0.0
        """What :meth:`worker_seen_seconds_ago` answers (tests set it)."""

    def enqueue(self, job_id: str, delay_seconds: float = 0.0) -> None:
        if self.broken:
            raise Unavailable("the fake queue is broken (test setting)")
        self.pending.append(job_id)
        self.enqueued.append(job_id)

    def length(self) -> int | None:
        return len(self.pending)

    def ping(self) -> None:
        if self.broken:
            raise Unavailable("the fake queue is broken (test setting)")

    def worker_seen_seconds_ago(self) -> float | None:
        return self.worker_seen

    def close(self) -> None:
        self.stop.set()

    def run_next(self, runner: Runner) -> object:
        """Run the oldest pending job; returns the runner's result."""
        return runner(self.pending.popleft(), self.stop)

    def drain(self, runner: Runner) -> list[object]:
        """Run pending jobs (including ones enqueued while running) until none are left."""
        results = []
        while self.pending:
            results.append(self.run_next(runner))
        return results


class InProcessQueue:
    """Runs jobs on ``workers`` threads of this process (one job per worker: one model in memory
    each). Delayed jobs wait on timers. Closing sets the stop event: a running job stops after its
    current view and goes back to ``queued``, so the next start resumes it."""

    kind = "inprocess"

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


class CeleryQueue:
    """Sends ``nr2.run_job(job_id)`` to the Celery queue; reads its length from Redis."""

    kind = "celery"

    def __init__(self, app: Celery, queue_name: str, broker_url: str) -> None:
        self.app = app
        self.queue_name = queue_name
        self.broker_url = broker_url
        self.broker_name = redacted_url(broker_url)
        """The broker URL without its password, for messages."""
        self._redis = None

    def _client(self):  # noqa: ANN202 - redis.Redis, imported lazily
        if self._redis is None:
            import redis

            self._redis = redis.Redis.from_url(self.broker_url, socket_timeout=5, socket_connect_timeout=5)
        return self._redis

    def enqueue(self, job_id: str, delay_seconds: float = 0.0) -> None:
        try:
            self.app.send_task(
                TASK_NAME,
                args=[job_id],
                queue=self.queue_name,
                countdown=delay_seconds or None,
                retry=True,
                retry_policy={"max_retries": 3, "interval_start": 0.2, "interval_step": 0.5},
            )
        except Exception as exc:  # kombu raises many connection error types
            raise Unavailable(f"the job queue ({self.broker_name}) did not take job {job_id}: {exc}") from exc

    def length(self) -> int | None:
        try:
            # Kombu's Redis transport keeps a queue in a list of its name (priority levels in
            # lists suffixed with a separator and the level).
            client = self._client()
            names = [self.queue_name] + [f"{self.queue_name}\x06\x16{p}" for p in range(1, 10)]
            return int(sum(client.llen(n) for n in names))
        except Exception:  # redis connection errors: the length is unknown, not an error
            return None

    def ping(self) -> None:
        try:
            self._client().ping()
        except Exception as exc:
            raise Unavailable(f"broker {self.broker_name} does not answer: {exc}") from exc

    def worker_seen_seconds_ago(self) -> float | None:
        """From the times the workers write every heartbeat (``worker.celery_app``); None also
        when Redis does not answer (the broker check says so)."""
        try:
            seen = self._client().hvals(workers_key(self.queue_name))
        except Exception:
            return None
        if not seen:
            return None
        return max(time.time() - max(float(v) for v in seen), 0.0)

    def close(self) -> None:
        if self._redis is not None:
            self._redis.close()
