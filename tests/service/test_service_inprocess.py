"""The embedded default: the in-process executor runs jobs inside the API process; a restart picks
up the jobs left queued or running."""

from __future__ import annotations

from pathlib import Path

from fastapi.testclient import TestClient
from svc_helpers import (
    LOCAL_CLIENT,
    WAIT_BUDGET,
    FakeQueue,
    make_settings,
    scene_dir,
    scene_files,
    upload,
    wait_until,
    zip_bytes,
)

from service.api.app import create_app
from service.context import build_services
from service.reconcile import reconcile
from worker.inprocess import InProcessQueue, inprocess_executor

PARAMS = {"num_depth": 16, "max_dim": 64}


def test_in_process_executor_runs_jobs(tmp_path: Path, tiny_checkpoint: Path) -> None:
    settings = make_settings(tmp_path, checkpoint=tiny_checkpoint)
    archive = zip_bytes(scene_files(scene_dir(tmp_path / "scene")))
    with TestClient(
        create_app(settings, maintenance=False, executor=inprocess_executor), client=LOCAL_CLIENT
    ) as client:
        services = client.app.state.services
        assert isinstance(services.queue, InProcessQueue)
        assert client.get("/options").json()["queue"] == "inprocess"
        ids = [upload(client, archive, PARAMS).json()["id"] for _ in range(2)]
        seen: list[float] = []
        etas: list[float | None] = []

        def done() -> bool:
            jobs = [client.get(f"/jobs/{i}").json() for i in ids]
            seen.append(jobs[0]["percent"])
            etas.extend(j["eta_seconds"] for j in jobs if j["status"] == "running" and 1 <= j["views_done"] < 3)
            return all(j["status"] in ("succeeded", "failed") for j in jobs)

        wait_until(done, timeout=WAIT_BUDGET, interval=0.02)
        for job_id in ids:
            job = client.get(f"/jobs/{job_id}").json()
            assert job["status"] == "succeeded", job["error"]
            assert job["eta_seconds"] == 0.0 and job["timings"]["mean_view_seconds"] > 0
        assert seen == sorted(seen), "percent went down"
        assert etas and all(eta is not None and eta >= 0 for eta in etas), "no ETA once a view was measured"
        wait_until(services.queue.idle, timeout=WAIT_BUDGET)


def test_restart_resumes_queued_and_stalled_jobs(tmp_path: Path, tiny_checkpoint: Path) -> None:
    settings = make_settings(tmp_path, checkpoint=tiny_checkpoint)
    archive = zip_bytes(scene_files(scene_dir(tmp_path / "scene")))
    # A first process queued two jobs and "died" with one of them running.
    first = build_services(settings, queue=FakeQueue())
    with TestClient(create_app(services=first, maintenance=False), client=LOCAL_CLIENT) as client:
        queued, running = (upload(client, archive, PARAMS).json()["id"] for _ in range(2))
    first.store.claim(running, "dead-host:1", max_attempts=3, stale_after_seconds=1)
    first.close()
    with TestClient(
        create_app(settings, maintenance=False, executor=inprocess_executor), client=LOCAL_CLIENT
    ) as client:

        def finished() -> bool:
            states = [client.get(f"/jobs/{i}").json()["status"] for i in (queued, running)]
            if any(s == "running" for s in states):
                # the stalled job goes back to the queue once its heartbeat is stale
                reconcile(client.app.state.services)
            return all(s == "succeeded" for s in states)

        wait_until(finished, timeout=WAIT_BUDGET, interval=0.1)
        assert client.get(f"/jobs/{running}").json()["attempts"] == 2
