"""The API with the fake queue and the real worker pipeline (tiny untrained network): every
endpoint and every status transition."""

from __future__ import annotations

import hashlib
import io
import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image
from svc_helpers import (
    LOCAL_CLIENT,
    FakeQueue,
    make_settings,
    scene_dir,
    scene_files,
    tar_bytes,
    upload,
    zip_bytes,
)
from svc_stack import free_port

from api_schemas.jobs import Job, JobStatus
from api_schemas.metrics import ReconstructionMetrics
from api_schemas.problems import PROBLEM_MEDIA_TYPE
from mvs.pipeline import reconstruct
from service.api.app import create_app
from service.context import build_services
from service.queues import CeleryQueue
from service.store.db import Database
from worker.celery_app import make_celery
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


@pytest.mark.parametrize("kind", ["depth", "confidence"])
def test_view_maps_in_every_format(client: TestClient, scene_zip: bytes, run_queued, tmp_path: Path, kind: str) -> None:
    from service.artifacts import pfm_to_array

    job = create_and_run(client, scene_zip, run_queued)
    folder = {"depth": "depths", "confidence": "confidence"}[kind]
    stored = {a["name"]: a for a in client.get(f"/jobs/{job.id}/artifacts").json()["items"]}[f"{folder}/00000001.pfm"]
    pfm = client.get(f"/jobs/{job.id}/{kind}/1", params={"format": "pfm"})
    assert pfm.status_code == 200 and pfm.content.startswith(b"Pf")
    assert hashlib.sha256(pfm.content).hexdigest() == stored["sha256"]
    assert pfm.content == client.get(f"/jobs/{job.id}/{kind}/1").content  # pfm is the default
    values = pfm_to_array(pfm.content)
    assert values.dtype == np.float32 and values.ndim == 2 and np.isfinite(values).all()

    npy = client.get(f"/jobs/{job.id}/{kind}/1", params={"format": "npy"})
    assert npy.status_code == 200 and npy.headers["content-type"] == "application/octet-stream"
    assert npy.headers["x-source-sha256"] == stored["sha256"]
    assert npy.headers["content-disposition"].endswith(f'{kind}_00000001.npy"')
    assert np.array_equal(np.load(io.BytesIO(npy.content), allow_pickle=False), values)

    png = client.get(f"/jobs/{job.id}/{kind}/1", params={"format": "png"})
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    pixels = np.asarray(Image.open(io.BytesIO(png.content)))
    assert pixels.dtype == np.uint16 and pixels.shape == values.shape
    lo, hi = float(png.headers["x-value-min"]), float(png.headers["x-value-max"])
    valid = values > 0
    assert (lo, hi) == pytest.approx((values[valid].min(), values[valid].max()))
    assert np.array_equal(pixels > 0, valid)
    restored = lo + (pixels[valid].astype(np.float64) - 1) / 65534 * (hi - lo)
    assert np.abs(restored - values[valid]).max() <= (hi - lo) / 65534

    # Conversions answer ranges and conditional requests like stored files.
    etags = {pfm.headers["etag"], npy.headers["etag"], png.headers["etag"]}
    assert len(etags) == 3 and all(stored["sha256"] in tag for tag in etags)
    part = client.get(f"/jobs/{job.id}/{kind}/1", params={"format": "npy"}, headers={"Range": "bytes=10-"})
    assert part.status_code == 206 and part.content == npy.content[10:]
    assert part.headers["content-range"] == f"bytes 10-{len(npy.content) - 1}/{len(npy.content)}"
    stale = client.get(
        f"/jobs/{job.id}/{kind}/1", params={"format": "png"}, headers={"Range": "bytes=0-3", "If-Range": '"old"'}
    )
    assert stale.status_code == 200 and stale.content == png.content  # the tag changed: the whole body
    cached = client.get(
        f"/jobs/{job.id}/{kind}/1", params={"format": "png"}, headers={"If-None-Match": png.headers["etag"]}
    )
    assert cached.status_code == 304 and cached.content == b""
    outside = client.get(
        f"/jobs/{job.id}/{kind}/1", params={"format": "npy"}, headers={"Range": f"bytes={len(npy.content)}-"}
    )
    assert outside.status_code == 416 and outside.headers["content-type"] == PROBLEM_MEDIA_TYPE


def test_ranges_on_the_point_cloud_and_any_artifact(client: TestClient, scene_zip: bytes, run_queued) -> None:
    job = create_and_run(client, scene_zip, run_queued)
    for path in ("pointcloud", "artifacts/metrics.json", "artifacts/previews/00000000_depth.png"):
        full = client.get(f"/jobs/{job.id}/{path}")
        assert full.status_code == 200 and full.headers["accept-ranges"] == "bytes"
        assert int(full.headers["content-length"]) == len(full.content) > 10
        head = client.get(f"/jobs/{job.id}/{path}", headers={"Range": "bytes=0-9"})
        assert head.status_code == 206 and head.content == full.content[:10], path
        rest = client.get(f"/jobs/{job.id}/{path}", headers={"Range": "bytes=10-", "If-Range": full.headers["etag"]})
        assert rest.status_code == 206 and head.content + rest.content == full.content, path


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
    assert ready["status"] == "ready" and set(ready["checks"]) == {"database", "storage", "broker"}
    assert ready["checks"]["database"] == {"ok": True, "detail": "sqlite database answers"}
    assert ready["checks"]["storage"] == {"ok": True, "detail": "file object storage answers"}
    assert ready["checks"]["broker"] == {"ok": True, "detail": "fake executor answers"}
    text = client.get("/metrics").text
    assert 'nr2_jobs{status="succeeded"} 1.0' in text
    assert "nr2_queue_length 0.0" in text and "nr2_view_seconds_count 3.0" in text
    assert 'nr2_http_request_duration_seconds_count{method="GET",route="/jobs/{job_id}",status="200"}' in text
    options = client.get("/options").json()
    assert options["defaults"]["num_depth"] == 256 and options["limits"]["max_views"] == 8
    # A job waiting for a worker, and one uploading.
    upload(client, scene_zip, PARAMS)
    client.post("/jobs", json={})
    text = client.get("/metrics").text
    assert "nr2_queue_length 1.0" in text and 'nr2_jobs{status="queued"} 1.0' in text
    assert 'nr2_jobs{status="uploading"} 1.0' in text and 'nr2_jobs{status="failed"} 0.0' in text
    assert 'nr2_http_request_duration_seconds_count{method="POST",route="/jobs",status="202"} 2.0' in text


def test_openapi_is_a_valid_document(client: TestClient) -> None:
    validator = pytest.importorskip("openapi_spec_validator", reason="openapi-spec-validator is not installed")
    validator.validate(client.get("/openapi.json").json())


def test_openapi_documents_every_route_and_answer(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    schemas = spec["components"]["schemas"]
    assert {"JobCreate", "Problem", "Job", "JobPage", "ReconstructionMetrics", "Readiness"} <= set(schemas)
    create = spec["paths"]["/jobs"]["post"]
    assert set(create["requestBody"]["content"]) == {"multipart/form-data", "application/json"}
    assert {"Idempotency-Key"} <= {p["name"] for p in create["parameters"]}
    assert {"200", "201", "202"} <= set(create["responses"])

    from service.api.routes import events, inspect, jobs, results, system

    served = {
        (method, route.path.replace(":path}", "}"))
        for module in (system, jobs, results, events, inspect)
        for route in module.router.routes
        for method in route.methods
    }
    documented = {(m.upper(), p) for p, ops in spec["paths"].items() for m in ops}
    assert served == documented
    operation_ids = [op["operationId"] for ops in spec["paths"].values() for op in ops.values()]
    assert len(operation_ids) == len(set(operation_ids))
    problem = {PROBLEM_MEDIA_TYPE: {"schema": {"$ref": "#/components/schemas/Problem"}}}
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            where = f"{method.upper()} {path}"
            responses = op["responses"]
            assert op.get("summary"), f"{where} has no summary"
            success = [code for code in responses if code.startswith("2")]
            assert success, f"{where} documents no success"
            for code in success:
                assert code == "204" or responses[code].get("content"), f"{where} {code} has no body documented"
            assert "500" in responses, f"{where} does not document the 500 problem"
            for code, answer in responses.items():
                if int(code) >= 400 and not (path == "/readyz" and code == "503"):
                    assert answer["content"] == problem, f"{where} {code} is not a problem-details body"
            if path.startswith("/jobs"):
                assert {"401", "404", "422"} <= set(responses), f"{where} lacks problem responses"
    for path in ("/jobs/{job_id}/pointcloud", "/jobs/{job_id}/depth/{view_id}", "/jobs/{job_id}/artifacts/{name}"):
        responses = spec["paths"][path]["get"]["responses"]
        assert {"200", "206", "304", "307", "416", "502"} <= set(responses), path
        assert "application/octet-stream" in responses["206"]["content"]
    readyz = spec["paths"]["/readyz"]["get"]["responses"]
    assert readyz["503"]["content"]["application/json"]["schema"]["$ref"].endswith("/Readiness")
    assert spec["paths"]["/metrics"]["get"]["responses"]["200"]["content"]


def test_readiness_reports_a_broken_broker(client: TestClient, fake_queue: FakeQueue) -> None:
    fake_queue.broken = True
    response = client.get("/readyz")
    body = response.json()
    assert response.status_code == 503 and body["status"] == "not ready"
    assert body["checks"]["broker"] == {
        "ok": False,
        "detail": "fake executor: Unavailable: the fake queue is broken (test setting)",
    }
    assert body["checks"]["database"]["ok"] and body["checks"]["storage"]["ok"]


def test_readiness_reports_a_broken_storage(client: TestClient, services) -> None:
    root = Path(services.storage.url.removeprefix("file://"))
    shutil.rmtree(root)
    root.write_text("not a folder any more")  # the local store cannot open anything under it
    response = client.get("/readyz")
    checks = response.json()["checks"]
    assert response.status_code == 503 and not checks["storage"]["ok"] and checks["database"]["ok"]
    assert checks["storage"]["detail"].startswith("file object storage: StorageError: ")
    assert "\n" not in checks["storage"]["detail"]


def test_readiness_reports_an_unreachable_database(services, tmp_path: Path) -> None:
    down = Database(f"postgresql+psycopg2://nr2:s3cret@127.0.0.1:{free_port()}/nr2")  # nothing listens there
    broken = replace(services, db=down)
    try:
        with TestClient(create_app(services=broken, maintenance=False), client=LOCAL_CLIENT) as client:
            response = client.get("/readyz")
    finally:
        down.dispose()
    checks = response.json()["checks"]
    assert response.status_code == 503 and not checks["database"]["ok"] and checks["storage"]["ok"]
    assert checks["database"]["detail"].startswith("postgresql database: OperationalError")
    assert "s3cret" not in response.text


def test_readiness_hides_the_broker_password(services) -> None:
    url = f"redis://:s3cret@127.0.0.1:{free_port()}/0"  # nothing listens there
    queue = CeleryQueue(make_celery(services.settings.model_copy(update={"broker_url": url})), "nr2-none", url)
    try:
        app = create_app(services=replace(services, queue=queue), maintenance=False)
        with TestClient(app, client=LOCAL_CLIENT) as client:
            response = client.get("/readyz")
    finally:
        queue.close()
    broker = response.json()["checks"]["broker"]
    assert response.status_code == 503 and not broker["ok"]
    assert broker["detail"].startswith("celery broker redis://:***@127.0.0.1:") and "s3cret" not in response.text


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


@pytest.mark.parametrize("fusion", ["d2hc", "fixed"])
def test_every_fusion_mode_runs_as_a_job(client: TestClient, scene_zip: bytes, run_queued, fusion: str) -> None:
    job = create_and_run(client, scene_zip, run_queued, PARAMS | {"fusion": fusion})
    assert job.status == JobStatus.succeeded, job.error
    assert job.params.fusion == fusion
    metrics = ReconstructionMetrics.model_validate(client.get(f"/jobs/{job.id}/metrics").json())
    assert metrics.fusion is not None and metrics.fusion.mode == fusion
    cloud = client.get(f"/jobs/{job.id}/pointcloud")
    assert cloud.status_code == 200 and cloud.content.startswith(b"ply")
    assert f"element vertex {metrics.scene.points}".encode() in cloud.content[:400]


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
