"""The API with the fake queue and the real worker pipeline (tiny untrained network): every
endpoint and every status transition."""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image
from svc_helpers import (
    LOCAL_CLIENT,
    make_settings,
    scene_dir,
    scene_files,
    tar_bytes,
    upload,
    zip_bytes,
)

from api_schemas.jobs import Job, JobStatus
from api_schemas.metrics import ReconstructionMetrics
from api_schemas.problems import PROBLEM_MEDIA_TYPE
from mvs.pipeline import reconstruct
from service.api.app import create_app
from service.context import build_services
from service.queues import FakeQueue
from worker.pipeline import WorkerContext, run_job

PARAMS = {"num_depth": 16, "max_dim": 64}


def create_and_run(client: TestClient, scene_zip: bytes, run_queued, params: dict | None = None) -> Job:
    response = upload(client, scene_zip, params or PARAMS)
    assert response.status_code == 202, response.text
    job = Job.model_validate(response.json())
    assert job.status == JobStatus.queued and response.headers["location"] == f"/jobs/{job.id}"
    run_queued()
    return Job.model_validate(client.get(f"/jobs/{job.id}").json())


def test_archive_job_end_to_end(client: TestClient, scene_zip: bytes, run_queued, fake_queue: FakeQueue) -> None:
    job = create_and_run(client, scene_zip, run_queued)
    assert fake_queue.enqueued == [job.id]
    assert job.status == JobStatus.succeeded, job.error
    assert (job.views_total, job.views_done, job.percent, job.attempts) == (3, 3, 100.0, 1)
    assert job.params.num_depth == 16 and job.input.views == 3 and job.input.files == 7
    assert job.timings.depth_seconds is not None and job.timings.mean_view_seconds is not None
    assert job.timings.total_seconds is not None and job.expires_at is not None

    artifacts = client.get(f"/jobs/{job.id}/artifacts").json()["items"]
    names = {a["name"] for a in artifacts}
    assert {"depths/00000000.pfm", "confidence/00000002.pfm", "cams/00000001_cam.txt"} <= names
    depth = client.get(f"/jobs/{job.id}/depth/0")
    assert depth.status_code == 200 and depth.content.startswith(b"Pf")
    by_name = {a["name"]: a for a in artifacts}
    assert depth.headers["etag"] == f'"{by_name["depths/00000000.pfm"]["sha256"]}"'
    npy = np.load(io.BytesIO(client.get(f"/jobs/{job.id}/depth/0", params={"format": "npy"}).content))
    assert npy.dtype == np.float32 and npy.ndim == 2
    png = client.get(f"/jobs/{job.id}/confidence/1", params={"format": "png"})
    assert png.headers["content-type"] == "image/png"
    assert np.asarray(Image.open(io.BytesIO(png.content))).shape == npy.shape

    cloud = client.get(f"/jobs/{job.id}/pointcloud")
    assert cloud.status_code == 200 and cloud.content.startswith(b"ply")
    assert cloud.headers["x-content-sha256"] == by_name["points.ply"]["sha256"]
    metrics = client.get(f"/jobs/{job.id}/metrics").json()
    assert ReconstructionMetrics.model_validate(metrics).views
    assert job.timings.fusion_seconds is not None and job.timings.metrics_seconds is not None
    preview = client.get(f"/jobs/{job.id}/artifacts/previews/00000000_depth.png")
    assert preview.status_code == 200 and preview.headers["content-type"] == "image/png"

    log = client.get(f"/jobs/{job.id}/log").json()
    messages = [line["message"] for line in log["lines"]]
    assert messages[0] == "job created" and any("view 2 computed" in m for m in messages)
    assert client.get(f"/jobs/{job.id}/log", params={"since": log["next"]}).json() == {"lines": [], "next": log["next"]}
    assert client.get(f"/jobs/{job.id}/log", params={"since": 1}).json()["lines"][0]["seq"] == 1


def test_range_requests_and_etags(client: TestClient, scene_zip: bytes, run_queued) -> None:
    job = create_and_run(client, scene_zip, run_queued)
    full = client.get(f"/jobs/{job.id}/depth/1").content
    part = client.get(f"/jobs/{job.id}/depth/1", headers={"Range": "bytes=2-9"})
    assert part.status_code == 206 and part.content == full[2:10]
    assert part.headers["content-range"] == f"bytes 2-9/{len(full)}"
    suffix = client.get(f"/jobs/{job.id}/depth/1", headers={"Range": "bytes=-5"})
    assert suffix.status_code == 206 and suffix.content == full[-5:]
    tail = client.get(f"/jobs/{job.id}/depth/1", headers={"Range": f"bytes={len(full) - 3}-"})
    assert tail.content == full[-3:]
    bad = client.get(f"/jobs/{job.id}/depth/1", headers={"Range": f"bytes={len(full)}-"})
    assert bad.status_code == 416 and bad.headers["content-range"] == f"bytes */{len(full)}"
    assert bad.headers["content-type"] == PROBLEM_MEDIA_TYPE
    etag = client.get(f"/jobs/{job.id}/depth/1").headers["etag"]
    assert client.get(f"/jobs/{job.id}/depth/1", headers={"If-None-Match": etag}).status_code == 304


def test_file_by_file_upload_then_commit(client: TestClient, scene: Path, run_queued) -> None:
    created = client.post("/jobs", json={"params": PARAMS})
    assert created.status_code == 201, created.text
    job_id = created.json()["id"]
    assert created.json()["status"] == "uploading"
    files = scene_files(scene)
    for path, data in files.items():
        response = client.put(f"/jobs/{job_id}/files/{path}", content=data)
        assert response.status_code == 201, response.text
    # Idempotent: sending a file again replaces it (200), nothing is counted twice.
    again = client.put(f"/jobs/{job_id}/files/pair.txt", content=files["pair.txt"])
    assert again.status_code == 200
    listed = client.get(f"/jobs/{job_id}/files").json()
    assert {f["path"] for f in listed} == set(files)
    assert client.get(f"/jobs/{job_id}").json()["input"]["files"] == len(files)
    committed = client.post(f"/jobs/{job_id}/commit")
    assert committed.status_code == 202 and committed.json()["status"] == "queued"
    assert client.post(f"/jobs/{job_id}/commit").json()["status"] == "queued"  # idempotent
    late = client.put(f"/jobs/{job_id}/files/pair.txt", content=files["pair.txt"])
    assert late.status_code == 409
    run_queued()
    assert client.get(f"/jobs/{job_id}").json()["status"] == "succeeded"


def test_checksum_header_is_verified(client: TestClient, scene: Path) -> None:
    job_id = client.post("/jobs", json={}).json()["id"]
    data = (scene / "pair.txt").read_bytes()
    bad = client.put(f"/jobs/{job_id}/files/pair.txt", content=data, headers={"X-Content-SHA256": "0" * 64})
    assert bad.status_code == 422 and "damaged" in bad.json()["detail"]
    assert client.get(f"/jobs/{job_id}/files").json() == []
    good = client.put(
        f"/jobs/{job_id}/files/pair.txt", content=data, headers={"X-Content-SHA256": hashlib.sha256(data).hexdigest()}
    )
    assert good.status_code == 201


def test_idempotency_key_returns_the_same_job(client: TestClient, scene_zip: bytes, fake_queue: FakeQueue) -> None:
    headers = {"Idempotency-Key": "click-1"}
    first = upload(client, scene_zip, PARAMS, headers)
    second = upload(client, scene_zip, PARAMS, headers)
    assert first.status_code == 202 and second.status_code == 200
    assert first.json()["id"] == second.json()["id"] and len(fake_queue.enqueued) == 1
    other = upload(client, scene_zip, {"num_depth": 32}, headers)
    assert other.status_code == 422 and other.json()["type"].endswith("idempotency-key-reused")
    assert client.get("/jobs").json()["total"] == 1
    json_first = client.post("/jobs", json={"params": PARAMS}, headers={"Idempotency-Key": "empty-1"})
    json_again = client.post("/jobs", json={"params": PARAMS}, headers={"Idempotency-Key": "empty-1"})
    assert (json_first.status_code, json_again.status_code) == (201, 200)
    assert json_first.json()["id"] == json_again.json()["id"]


def test_list_is_paginated_and_filtered(client: TestClient, scene_zip: bytes) -> None:
    ids = [client.post("/jobs", json={}).json()["id"] for _ in range(3)]
    queued = upload(client, scene_zip, PARAMS).json()["id"]
    page = client.get("/jobs", params={"limit": 2}).json()
    assert page["total"] == 4 and [j["id"] for j in page["items"]] == [queued, ids[2]]
    rest = client.get("/jobs", params={"limit": 2, "offset": 2}).json()
    assert [j["id"] for j in rest["items"]] == [ids[1], ids[0]]
    only = client.get("/jobs", params={"status": "queued"}).json()
    assert [j["id"] for j in only["items"]] == [queued]
    assert client.get("/jobs", params={"status": "bogus"}).status_code == 422


def test_cancel_uploading_queued_and_running(client: TestClient, scene_zip: bytes, fake_queue, worker_ctx) -> None:
    uploading = client.post("/jobs", json={}).json()["id"]
    assert client.post(f"/jobs/{uploading}/cancel").json()["status"] == "canceled"
    assert client.post(f"/jobs/{uploading}/cancel").status_code == 409
    assert client.post(f"/jobs/{uploading}/commit").status_code == 409

    queued = upload(client, scene_zip, PARAMS).json()["id"]
    assert client.post(f"/jobs/{queued}/cancel").json()["status"] == "canceled"

    running = upload(client, scene_zip, PARAMS).json()["id"]
    original = worker_ctx.engine._reconstruct

    def cancel_after_first_view(*args, progress, **kwargs):
        def relay(event):
            progress(event)
            if event.view_id is not None:
                assert client.post(f"/jobs/{running}/cancel").json()["cancel_requested"]

        return reconstruct(*args, progress=relay, **kwargs)

    worker_ctx.engine._reconstruct = cancel_after_first_view
    try:
        results = [run_job(job_id, worker_ctx) for job_id in list(fake_queue.pending)]
    finally:
        worker_ctx.engine._reconstruct = original
    assert [str(r) for r in results] == ["finished", "canceled"]
    job = client.get(f"/jobs/{running}").json()
    assert job["status"] == "canceled" and job["views_done"] == 1
    assert client.get(f"/jobs/{running}/pointcloud").status_code == 404


def test_results_before_they_exist(client: TestClient, scene_zip: bytes) -> None:
    job_id = upload(client, scene_zip, PARAMS).json()["id"]
    for path in ("pointcloud", "depth/0", "confidence/0", "metrics"):
        response = client.get(f"/jobs/{job_id}/{path}")
        assert response.status_code == 409, path
        assert "not ready yet" in response.json()["detail"]


def test_delete_removes_job_and_files(client: TestClient, scene_zip: bytes, run_queued, services) -> None:
    job = create_and_run(client, scene_zip, run_queued)
    assert services.storage.list(f"jobs/{job.id}/")
    assert client.delete(f"/jobs/{job.id}").status_code == 204
    assert client.get(f"/jobs/{job.id}").status_code == 404
    assert client.delete(f"/jobs/{job.id}").status_code == 404
    assert services.storage.list(f"jobs/{job.id}/") == [] and not services.store.exists(job.id)


def test_events_stream_progress_until_the_end(client: TestClient, scene_zip: bytes, run_queued) -> None:
    job = create_and_run(client, scene_zip, run_queued)
    with client.stream("GET", f"/jobs/{job.id}/events") as response:
        assert response.headers["content-type"].startswith("text/event-stream")
        text = "".join(response.iter_text())
    events = [block for block in text.split("\n\n") if block.startswith("event:")]
    kinds = [block.split("\n", 1)[0].removeprefix("event: ") for block in events]
    assert kinds[-1] == "end" and "progress" in kinds and kinds.count("log") >= 5
    progress = [json.loads(b.split("data: ", 1)[1]) for b in events if b.startswith("event: progress")]
    assert progress[-1]["status"] == "succeeded"
    last_id = [line for line in events[-2].split("\n") if line.startswith("id: ")][0][4:]
    with client.stream("GET", f"/jobs/{job.id}/events", headers={"Last-Event-ID": last_id}) as response:
        resumed = "".join(response.iter_text())
    assert "event: log" not in resumed and "event: end" in resumed


def test_metrics_health_options_and_openapi(client: TestClient, scene_zip: bytes, run_queued) -> None:
    create_and_run(client, scene_zip, run_queued)
    assert client.get("/healthz").json()["status"] == "ok"
    ready = client.get("/readyz").json()
    assert ready["status"] == "ready" and set(ready["checks"]) == {"database", "storage", "queue"}
    text = client.get("/metrics").text
    assert 'nr2_jobs{status="succeeded"} 1.0' in text
    assert "nr2_queue_length 0.0" in text and "nr2_view_seconds_count 3.0" in text
    assert 'nr2_http_request_duration_seconds_count{method="GET",route="/jobs/{job_id}",status="200"}' in text
    options = client.get("/options").json()
    assert options["defaults"]["num_depth"] == 256 and options["limits"]["max_views"] == 8
    spec = client.get("/openapi.json").json()
    assert "JobCreate" in spec["components"]["schemas"] and "Problem" in spec["components"]["schemas"]
    create = spec["paths"]["/jobs"]["post"]
    assert set(create["requestBody"]["content"]) == {"multipart/form-data", "application/json"}
    for path, methods in spec["paths"].items():
        if path.startswith("/jobs"):
            for op in methods.values():
                assert {"404", "422"} <= set(op["responses"]), f"{path} lacks problem responses"


def test_readiness_reports_a_broken_queue(client: TestClient, fake_queue: FakeQueue) -> None:
    fake_queue.broken = True
    response = client.get("/readyz")
    assert response.status_code == 503 and response.json()["checks"]["queue"]["ok"] is False


def test_enqueue_failure_leaves_a_queued_job_for_the_reconciler(
    client: TestClient, scene_zip: bytes, fake_queue: FakeQueue, services
) -> None:
    from service.reconcile import reconcile

    fake_queue.broken = True
    response = upload(client, scene_zip, PARAMS)
    assert response.status_code == 202 and response.json()["status"] == "queued"
    assert fake_queue.enqueued == [] and services.store.unenqueued() == [response.json()["id"]]
    fake_queue.broken = False
    assert reconcile(services).enqueued == [response.json()["id"]]
    assert fake_queue.enqueued == [response.json()["id"]] and services.store.unenqueued() == []


def test_zip_with_a_top_level_folder(client: TestClient, scene: Path, run_queued) -> None:
    archive = zip_bytes(scene_files(scene, prefix="scan1/") | {"__MACOSX/._x": b"junk"})
    job = create_and_run(client, archive, run_queued)
    assert job.status == JobStatus.succeeded and job.input.files == 7


@pytest.mark.parametrize("fmt", ["w:gz", "w"])
def test_tar_archives(client: TestClient, scene: Path, run_queued, fmt: str) -> None:
    job = create_and_run(client, tar_bytes(scene_files(scene), mode=fmt), run_queued)
    assert job.status == JobStatus.succeeded


def test_view_subset(client: TestClient, scene: Path, run_queued, tmp_path: Path) -> None:
    big = scene_dir(tmp_path / "four", views=4)
    job = create_and_run(client, zip_bytes(scene_files(big)), run_queued, PARAMS | {"views": [1, 0]})
    assert job.status == JobStatus.succeeded and job.views_total == 2 and job.params.views == [0, 1]
    missing = client.get(f"/jobs/{job.id}/depth/3")
    assert missing.status_code == 404 and "has no depth map of view 3" in missing.json()["detail"]
    assert client.get(f"/jobs/{job.id}/depth/1").status_code == 200


def test_the_api_on_sqlite_and_postgresql(database_url: str, tmp_path: Path, scene_zip: bytes, engine) -> None:
    queue = FakeQueue()
    services = build_services(make_settings(tmp_path, database_url=database_url), queue=queue)
    ctx = WorkerContext(services.settings, services.store, services.storage, engine, worker_id="w:1")
    try:
        with TestClient(create_app(services=services, maintenance=False), client=LOCAL_CLIENT) as client:
            done = upload(client, scene_zip, PARAMS).json()["id"]
            canceled = upload(client, scene_zip, PARAMS).json()["id"]
            assert client.post(f"/jobs/{canceled}/cancel").json()["status"] == "canceled"
            assert [str(run_job(j, ctx)) for j in list(queue.pending)] == ["succeeded", "finished"]
            assert client.get(f"/jobs/{done}").json()["status"] == "succeeded"
            assert client.get("/jobs", params={"status": "canceled"}).json()["total"] == 1
            assert client.get(f"/jobs/{done}/depth/2").status_code == 200
    finally:
        services.close()
