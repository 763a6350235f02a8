"""What the main process of a Celery worker does besides running jobs: say it is alive, and recover
the jobs of dead workers even when no API process runs.

- Every ``heartbeat_seconds`` it writes the time into the Redis hash ``nr2:workers:{queue}``
  (field: the worker's hostname). The API reads the newest time: ``/readyz`` and every queued job
  say "no worker has been seen for N s" when it is older than ``stale_after_seconds``.
- Every ``reconcile_seconds`` it runs :func:`service.reconcile.reconcile`, as each API process does:
  a running job whose heartbeat is older than ``stale_after_seconds`` (its worker was killed) goes
  back to the queue, and a committed job the queue never got is sent to it.

Recovery path of a job whose whole worker was killed (``kill -9``): its job heartbeat stops; the
next reconcile pass of any API process or any other worker after ``stale_after_seconds`` re-queues
it; a worker claims it and restores the views already stored. With the defaults (job heartbeat
10 s, stale after 45 s, reconcile every 15 s) that is 45 to 60 s after the kill. The killed worker's
unacknowledged Celery message is redelivered by Redis after ``visibility_timeout_seconds``; by then
the job is finished and the redelivered message is dropped by the claim.
"""

from __future__ import annotations

import logging
import threading
import time

from service.queues import workers_key
from service.settings import Settings

log = logging.getLogger(__name__)

FORGET_AFTER_SECONDS = 86400.0
"""A worker entry older than this is removed from the hash (workers come and go)."""


class WorkerLiveness(threading.Thread):
    """The heartbeat and reconcile loop of one worker's main process."""

    def __init__(self, settings: Settings, hostname: str) -> None:
        super().__init__(name="nr2-worker-liveness", daemon=True)
        self.settings = settings
        self.hostname = hostname
        self.stopped = threading.Event()
        self._services = None

    def beat(self) -> None:
        import redis

        client = redis.Redis.from_url(self.settings.broker_url, socket_timeout=5, socket_connect_timeout=5)
        try:
            key = workers_key(self.settings.celery_queue)
            now = time.time()
            client.hset(key, self.hostname, repr(now))
            for name, value in client.hgetall(key).items():
                if now - float(value) > FORGET_AFTER_SECONDS:
                    client.hdel(key, name)
        finally:
            client.close()

    def reconcile(self) -> None:
        from service.context import build_services
        from service.reconcile import reconcile
        from service.settings import QueueKind

        if self._services is None:
            # A Celery worker hands the jobs it recovers to Celery, whatever NR2_QUEUE says.
            self._services = build_services(self.settings.model_copy(update={"queue": QueueKind.celery}))
        reconcile(self._services)

    def run(self) -> None:
        next_reconcile = time.monotonic() + self.settings.reconcile_seconds
        while not self.stopped.is_set():
            try:
                self.beat()
                if time.monotonic() >= next_reconcile:
                    next_reconcile = time.monotonic() + self.settings.reconcile_seconds
                    self.reconcile()
            except Exception:  # keep beating through a Redis or database outage
                log.exception("worker liveness pass failed")
            self.stopped.wait(self.settings.heartbeat_seconds)

    def stop(self) -> None:
        self.stopped.set()
        if self.is_alive():
            self.join(timeout=10)
        try:
            import redis

            client = redis.Redis.from_url(self.settings.broker_url, socket_timeout=5, socket_connect_timeout=5)
            client.hdel(workers_key(self.settings.celery_queue), self.hostname)
            client.close()
        except Exception:
            log.warning("could not remove this worker from %s", workers_key(self.settings.celery_queue))
        if self._services is not None:
            self._services.close()
