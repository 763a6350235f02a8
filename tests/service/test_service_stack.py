"""The real stack: PostgreSQL, Redis, a real Celery worker process (``nr2 worker``), an
S3-protocol server (moto), the API, and a small generated scene end to end; then a worker process
killed in the middle of a job, and the job finishing without recomputing its stored views."""

from __future__ import annotations

import hashlib
import json
import os
import signal
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from svc_helpers import LOCAL_CLIENT, make_settings, pg_schema_url, scene_dir, scene_files, upload, zip_bytes
from svc_stack import (
    REDIS_URL,
    S3_CREDENTIALS,
    VENV_BIN,
    WAIT_BUDGET,
    Process,
    moto_s3,
    process_env,
    redis_available,
    unique_queue,
    wait_for,
)

from service.api.app import create_app
from service.queues import CeleryQueue
from service.settings import Settings

pytestmark = pytest.mark.stack

PARAMS = {"num_depth": 32, "max_dim": 128, "num_src": 2}
BUCKET = "nr2-stack"


@pytest.fixture
def stack(tmp_path: Path, pg_database: str, tiny_checkpoint: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator:
    if not redis_available():
        pytest.skip(f"Redis is not reachable at {REDIS_URL}")
    with moto_s3(BUCKET) as endpoint:
        for name, value in S3_CREDENTIALS.items():
            monkeypatch.setenv(name, value)
        env = {
            "NR2_DATABASE_URL": pg_schema_url(pg_database),
            "NR2_STORAGE_URL": f"s3://{BUCKET}/nr2",
            "NR2_S3_ENDPOINT": endpoint,
            "NR2_S3_ALLOW_HTTP": "true",
            "NR2_QUEUE": "celery",
            "NR2_BROKER_URL": REDIS_URL,
            "NR2_CELERY_QUEUE": unique_queue(),
            "NR2_CHECKPOINT": str(tiny_checkpoint),
            "NR2_DEVICE": "cpu",
            "NR2_HEARTBEAT_SECONDS": "0.5",
            "NR2_STALE_AFTER_SECONDS": "3",
            "NR2_DATA_DIR": str(tmp_path / "worker-data"),
            "NR2_MAX_VIEWS": "16",
        }
        settings: Settings = make_settings(
            tmp_path,
            **{k.removeprefix("NR2_").lower(): v for k, v in env.items() if k != "NR2_DATA_DIR"},
        )
        worker = Process("worker", [str(VENV_BIN / "nr2"), "worker"], process_env(env | S3_CREDENTIALS), tmp_path)
        try:
            with TestClient(create_app(settings, maintenance=False), client=LOCAL_CLIENT) as client:
                wait_for(
                    lambda: "ready" in worker.log(), WAIT_BUDGET, "the Celery worker to start", processes=(worker,)
                )
                yield client, worker
        finally:
            worker.stop()


def sse_events(client: TestClient, job_id: str) -> list[tuple[str, dict]]:
    events = []
    with client.stream("GET", f"/jobs/{job_id}/events") as response:
        kind = None
        for line in response.iter_lines():
            if line.startswith("event: "):
                kind = line[7:]
            elif line.startswith("data: ") and kind:
                events.append((kind, json.loads(line[6:])))
                if kind == "end":
                    break
    return events


def fetch(client: TestClient, path: str) -> bytes:
    """A download through the API: a redirect to a presigned S3 URL, followed."""
    response = client.get(path, follow_redirects=False)
    assert response.status_code == 307, response.text
    assert response.headers["location"].startswith("http://127.0.0.1:")
    return httpx.get(response.headers["location"], timeout=10).raise_for_status().content


def test_real_stack_end_to_end_and_a_killed_worker(stack, tmp_path: Path) -> None:
    client, worker = stack
    assert isinstance(client.app.state.services.queue, CeleryQueue)
    ready = client.get("/readyz").json()
    assert ready["status"] == "ready", ready
    archive = zip_bytes(scene_files(scene_dir(tmp_path / "scene", views=8, size=(128, 96))))

    # 1. A job end to end, watched through server-sent events.
    job_id = upload(client, archive, PARAMS).json()["id"]
    events = sse_events(client, job_id)
    progress = [data for kind, data in events if kind == "progress"]
    assert events[-1] == ("end", {"id": job_id, "status": "succeeded"}), events[-3:]
    percents = [p["percent"] for p in progress]
    assert percents == sorted(percents) and percents[-1] == 100.0
    assert {p["views_done"] for p in progress} >= {8}
    measuring = [p for p in progress if p["status"] == "running" and 1 <= p["views_done"] < 8]
    assert measuring and all(p["eta_seconds"] is not None for p in measuring), "no ETA from the measured views"
    job = client.get(f"/jobs/{job_id}").json()
    assert (job["status"], job["attempts"], job["views_done"]) == ("succeeded", 1, 8)
    artifacts = {a["name"]: a for a in client.get(f"/jobs/{job_id}/artifacts").json()["items"]}
    depth = fetch(client, f"/jobs/{job_id}/depth/3")
    assert hashlib.sha256(depth).hexdigest() == artifacts["depths/00000003.pfm"]["sha256"]
    assert client.get("/metrics").text.count('nr2_jobs{status="succeeded"} 1.0') == 1

    # 2. The worker process running a job is killed after some views; the job still succeeds.
    second = upload(client, archive, PARAMS).json()["id"]
    store = client.app.state.services.store
    pid_of_runner = wait_for(
        lambda: (lambda j: j.worker if j.status == "running" and 1 <= j.views_done <= 4 else None)(store.get(second)),
        WAIT_BUDGET,
        "the second job to store a view",
        interval=0.02,
        processes=(worker,),
    )
    pid = int(pid_of_runner.rsplit(":", 1)[1])
    assert pid in worker.children(), "the job should run in a prefork child of the worker"
    stored_before = {v.view_id for v in store.views(second)}
    os.kill(pid, signal.SIGKILL)

    final = wait_for(
        lambda: (lambda j: j if j["status"] in ("succeeded", "failed") else None)(client.get(f"/jobs/{second}").json()),
        WAIT_BUDGET,
        "the killed job to finish",
        interval=0.2,
        processes=(worker,),
    )
    assert final["status"] == "succeeded", final["error"]
    assert final["attempts"] == 2
    views = {v.view_id: v.attempt for v in store.views(second)}
    assert set(views) == set(range(8))
    assert all(views[v] == 1 for v in stored_before), "a view stored before the kill was recomputed"
    arts = {a.name: a for a in store.artifacts(second)}
    assert all(arts[f"depths/{v:08d}.pfm"].attempt == 1 for v in stored_before)
    log = [line["message"] for line in client.get(f"/jobs/{second}/log").json()["lines"]]
    assert any("restored" in m and "not recomputed" in m for m in log), log
    assert "WorkerLostError" in worker.log() or "exited with 'signal 9" in worker.log()
    assert worker.alive()

    # 3. The fused point cloud.
    assert "points.ply" in artifacts
    cloud = fetch(client, f"/jobs/{job_id}/pointcloud")
    assert cloud.startswith(b"ply") and hashlib.sha256(cloud).hexdigest() == artifacts["points.ply"]["sha256"]


def test_celery_queue_length_is_read_from_redis(settings: Settings) -> None:
    """``nr2_queue_length`` with Celery: the messages waiting in the Redis list of the queue."""
    if not redis_available():
        pytest.skip(f"Redis is not reachable at {REDIS_URL}")
    import redis

    from service.context import build_services
    from worker.celery_app import make_celery

    name = unique_queue()
    celery_settings = settings.model_copy(update={"broker_url": REDIS_URL, "celery_queue": name})
    queue = CeleryQueue(make_celery(celery_settings), name, REDIS_URL)
    services = build_services(celery_settings, queue=queue)
    try:
        assert queue.length() == 0
        queue.enqueue("0" * 32)
        queue.enqueue("1" * 32, delay_seconds=30)  # a delayed job waits in the same list
        assert queue.length() == 2
        with TestClient(create_app(services=services, maintenance=False), client=LOCAL_CLIENT) as client:
            assert "nr2_queue_length 2.0" in client.get("/metrics").text
            assert client.get("/readyz").json()["checks"]["broker"]["ok"]
    finally:
        redis.Redis.from_url(REDIS_URL).delete(name)
        services.close()
