"""The queue interface the API sends committed jobs to, and its Celery implementation.

- :class:`CeleryQueue`: Celery over Redis, for workers on any number of machines.
- ``worker.inprocess.InProcessQueue``: a thread pool inside the API process, the embedded default
  (no broker). It runs the worker's pipeline, so it is the worker's: the caller that builds the API
  (``nr2 serve``) hands it over as a ``service.context.QueueFactory`` (``service`` never imports ``worker``).
- Tests use a fake that records job ids (``tests/service/svc_helpers.py``).

A queue carries job ids only. The job store is the truth: a lost or duplicated message is
harmless, because the worker's claim (``JobStore.claim``) decides whether a delivery runs.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator, Mapping
from typing import TYPE_CHECKING, Any, Protocol

from service.errors import Unavailable
from service.settings import Settings, get_settings, redacted_url

if TYPE_CHECKING:
    from celery import Celery

log = logging.getLogger(__name__)

TASK_NAME = "nr2.run_job"


class JobQueue(Protocol):
    """Where committed jobs go."""

    kind: str
    starts_empty: bool
    """True when the queue lives in this process only (lost on restart): the API then hands it every
    queued job at start."""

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


def celery_app(settings: Settings | None = None) -> Celery:
    """A Celery app configured for nr2, without tasks (the worker adds ``nr2.run_job``); ``settings``
    None reads them on first use."""
    from celery import Celery

    def source() -> Settings:
        return settings if settings is not None else get_settings()

    app = Celery("nr2", set_as_current=False)
    app.config_from_object(_LazyConfig(source))
    return app


class CeleryQueue:
    """Sends ``nr2.run_job(job_id)`` to the Celery queue; reads its length from Redis."""

    kind = "celery"
    starts_empty = False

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
