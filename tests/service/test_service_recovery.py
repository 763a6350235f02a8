"""Who notices that workers are gone: ``/readyz`` and every queued job say "no worker has been seen
for N s"; a Celery worker's main process writes its liveness to Redis, which the API reads."""

from __future__ import annotations

import time

import pytest
from fastapi.testclient import TestClient
from svc_helpers import FakeQueue, upload
from svc_stack import REDIS_URL, redis_available, unique_queue

from service.context import Services
from service.queues import CeleryQueue, workers_key
from service.settings import Settings


@pytest.mark.parametrize(
    ("seen", "expected"),
    [
        (None, "no worker has been seen on the fake queue; start one (nr2 worker)"),
        (500.0, "no worker has been seen for 500 s; start one (nr2 worker)"),
        (0.2, None),
    ],
)
def test_readyz_and_queued_jobs_say_when_no_worker_was_seen(
    client: TestClient, fake_queue: FakeQueue, scene_zip: bytes, seen: float | None, expected: str | None
) -> None:
    fake_queue.worker_seen = seen
    ready = client.get("/readyz")
    assert ready.status_code == 200 and ready.json()["status"] == "ready"
    workers = ready.json()["workers"]
    assert workers["ok"] is (expected is None)
    assert workers["detail"] == (expected or "a worker was seen within the stale time")
    job_id = upload(client, scene_zip, {"num_depth": 16}).json()["id"]
    assert client.get(f"/jobs/{job_id}").json()["notice"] == expected
    assert client.get("/jobs").json()["items"][0]["notice"] == expected
    client.post(f"/jobs/{job_id}/cancel")
    assert client.get(f"/jobs/{job_id}").json()["notice"] is None, "only a queued job waits for a worker"


def test_a_celery_worker_liveness_reaches_the_api(settings: Settings, services: Services) -> None:
    if not redis_available():
        pytest.skip(f"Redis is not reachable at {REDIS_URL}")
    import redis

    from worker.celery_app import make_celery
    from worker.liveness import WorkerLiveness

    name = unique_queue()
    worker_settings = settings.model_copy(update={"broker_url": REDIS_URL, "celery_queue": name})
    queue = CeleryQueue(make_celery(worker_settings), name, REDIS_URL)
    client = redis.Redis.from_url(REDIS_URL)
    try:
        assert queue.worker_seen_seconds_ago() is None
        liveness = WorkerLiveness(worker_settings, "nr2@test-host")
        liveness.beat()
        seen = queue.worker_seen_seconds_ago()
        assert seen is not None and 0 <= seen < 60
        client.hset(workers_key(name), "nr2@test-host", repr(time.time() - 400))
        assert queue.worker_seen_seconds_ago() >= 400
        client.hset(workers_key(name), "nr2@gone", repr(time.time() - 2 * 86400))
        liveness.beat()
        assert set(client.hkeys(workers_key(name))) == {b"nr2@test-host"}, "a long-gone worker was kept"
        liveness.stop()
        assert queue.worker_seen_seconds_ago() is None
    finally:
        client.delete(workers_key(name))
        client.close()
        queue.close()
