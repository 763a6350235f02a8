"""Retention: finished jobs and abandoned uploads expire and are removed (objects, then rows);
deleted jobs go at once (after their worker stops); orphaned objects and scratch go too."""

from __future__ import annotations

import os
import time
from datetime import UTC, datetime, timedelta

from fastapi.testclient import TestClient
from svc_helpers import LOCAL_CLIENT, WAIT_BUDGET, FakeQueue, make_settings, upload, wait_until

from api_schemas.jobs import JobStatus
from service.api.app import create_app
from service.context import Services, build_services
from service.reconcile import cleanup, reconcile
from worker.pipeline import WorkerContext, run_job

PARAMS = {"num_depth": 16, "max_dim": 64}


def later(seconds: float) -> datetime:
    return datetime.now(UTC) + timedelta(seconds=seconds)


def test_finished_jobs_expire_after_the_retention_time(
    client: TestClient, services: Services, scene_zip: bytes, worker_ctx: WorkerContext
) -> None:
    job_id = upload(client, scene_zip, PARAMS).json()["id"]
    assert run_job(job_id, worker_ctx) == JobStatus.succeeded
    keep = upload(client, scene_zip, PARAMS).json()["id"]  # queued: never expires
    retention = services.settings.retention_seconds
    assert cleanup(services, now=later(retention - 60)).removed == []
    report = cleanup(services, now=later(retention + 60))
    assert report.removed == [job_id]
    assert services.storage.list(f"jobs/{job_id}/") == [] and not services.store.exists(job_id)
    assert client.get(f"/jobs/{job_id}").status_code == 404
    assert client.get(f"/jobs/{keep}").json()["status"] == "queued" and services.storage.list(f"jobs/{keep}/")


def test_abandoned_uploads_are_removed(client: TestClient, services: Services, scene_zip: bytes) -> None:
    job_id = client.post("/jobs", json={}).json()["id"]
    client.put(f"/jobs/{job_id}/files/pair.txt", content=b"1\n0\n0\n")
    ttl = services.settings.upload_ttl_seconds
    assert client.get(f"/jobs/{job_id}").json()["expires_at"] is not None
    assert cleanup(services, now=later(ttl - 60)).abandoned_uploads == []
    report = cleanup(services, now=later(ttl + 60))
    assert report.abandoned_uploads == [job_id] and report.removed == [job_id]
    assert services.storage.list("") == []


def test_a_job_deleted_while_running_is_removed_once_its_worker_stops(
    client: TestClient, services: Services, scene_zip: bytes, worker_ctx: WorkerContext
) -> None:
    job_id = upload(client, scene_zip, PARAMS).json()["id"]
    services.store.claim(job_id, worker_ctx.worker_id, max_attempts=3, stale_after_seconds=60)
    assert client.delete(f"/jobs/{job_id}").status_code == 204
    assert client.get(f"/jobs/{job_id}").status_code == 404
    assert cleanup(services).removed == []  # its worker still runs it
    services.store.finish(job_id, worker_ctx.worker_id, JobStatus.canceled, retention_seconds=3600)
    assert cleanup(services).removed == [job_id]
    assert services.storage.list("") == []


def test_orphaned_objects_and_stale_scratch_are_removed(services: Services) -> None:
    services.storage.put_bytes("jobs/ffffffffffffffffffffffffffffffff/input/pair.txt", b"x")
    stale = services.settings.resolved_work_dir / "incoming" / "form-old"
    stale.mkdir(parents=True)
    fresh = stale.with_name("form-new")
    fresh.mkdir()
    old = time.time() - services.settings.upload_ttl_seconds - 10
    os.utime(stale, (old, old))
    report = cleanup(services)
    assert report.orphans == ["ffffffffffffffffffffffffffffffff"] and report.scratch == 1
    assert services.storage.list("") == [] and not stale.exists() and fresh.exists()


def test_reconcile_requeues_a_job_whose_worker_vanished(
    client: TestClient, services: Services, scene_zip: bytes, fake_queue
) -> None:
    job_id = upload(client, scene_zip, PARAMS).json()["id"]
    fake_queue.pending.clear()
    services.store.claim(job_id, "gone:1", max_attempts=3, stale_after_seconds=60)
    assert reconcile(services).requeued == []
    time.sleep(services.settings.stale_after_seconds + 0.1)
    report = reconcile(services)
    assert report.requeued == [job_id] and report.enqueued == [job_id] and list(fake_queue.pending) == [job_id]
    assert client.get(f"/jobs/{job_id}").json()["status"] == "queued"


def test_the_api_process_cleans_up_on_its_own(tmp_path, scene_zip: bytes, engine) -> None:
    """The maintenance thread of the API applies retention without anyone calling it."""
    settings = make_settings(tmp_path, reconcile_seconds=0.2, retention_seconds=1.5, upload_ttl_seconds=1.5)
    services = build_services(settings, queue=FakeQueue())
    ctx = WorkerContext(settings, services.store, services.storage, engine, worker_id="w:1")
    try:
        with TestClient(create_app(services=services, maintenance=True), client=LOCAL_CLIENT) as client:
            finished = upload(client, scene_zip, PARAMS).json()["id"]
            assert run_job(finished, ctx) == JobStatus.succeeded
            abandoned = client.post("/jobs", json={}).json()["id"]
            assert client.put(f"/jobs/{abandoned}/files/pair.txt", content=b"1\n0\n0\n").status_code == 201
            expires = {j: client.get(f"/jobs/{j}").json()["expires_at"] for j in (finished, abandoned)}
            assert all(expires.values()), expires
            assert services.storage.list(f"jobs/{finished}/") and services.storage.list(f"jobs/{abandoned}/")

            def gone() -> bool:
                return all(client.get(f"/jobs/{j}").status_code == 404 for j in (finished, abandoned))

            wait_until(gone, timeout=WAIT_BUDGET, interval=0.1)
            assert services.storage.list("") == []
            assert not services.store.exists(finished) and not services.store.exists(abandoned)
    finally:
        services.close()
