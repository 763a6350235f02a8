"""What a new user tripped on, on the server side (issue 11): ``/docs`` offline, ``/metrics``
counting the caller's jobs only, adopting the jobs made before the first key, and the warning when
the last key is revoked."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from svc_helpers import LOCAL_CLIENT, upload
from test_service_cli import env, run  # noqa: F401 - the fixture of the CLI tests

from service.api.app import create_app
from service.context import Services


def test_docs_are_served_from_the_package_without_a_cdn(client: TestClient) -> None:
    page = client.get("/docs")
    assert page.status_code == 200 and "swagger-ui" in page.text
    urls = re.findall(r"""(?:src|href)=["']([^"']+)["']|url: *['"]([^'"]+)['"]""", page.text)
    used = {a or b for a, b in urls}
    assert used and all(u.startswith("/") for u in used), f"an asset is not served by the API: {used}"
    for url in used:
        answer = client.get(url)
        assert answer.status_code == 200 and len(answer.content) > 100, url
    assert client.get("/redoc").status_code == 404


def test_metrics_count_the_callers_jobs_only(services: Services, scene_zip: bytes) -> None:
    _, alice = services.keys.create("alice")
    _, bob = services.keys.create("bob")
    with TestClient(create_app(services=services, maintenance=False), client=LOCAL_CLIENT) as client:
        for _ in range(3):
            assert upload(client, scene_zip, {"num_depth": 16}, {"X-API-Key": alice}).status_code == 202
        assert upload(client, scene_zip, {"num_depth": 16}, {"X-API-Key": bob}).status_code == 202
        assert 'nr2_jobs{status="queued"} 3.0' in client.get("/metrics", headers={"X-API-Key": alice}).text
        assert 'nr2_jobs{status="queued"} 1.0' in client.get("/metrics", headers={"X-API-Key": bob}).text
        assert client.get("/metrics").status_code == 401
    public = services.settings.model_copy(update={"public_metrics": True})
    services.settings = public
    with TestClient(create_app(services=services, maintenance=False), client=LOCAL_CLIENT) as client:
        assert 'nr2_jobs{status="queued"} 4.0' in client.get("/metrics").text


def test_the_first_key_can_adopt_the_jobs_made_without_one(env: dict[str, str], tmp_path: Path) -> None:  # noqa: F811
    from service.context import build_services
    from service.settings import get_settings
    from worker.inprocess import inprocess_executor

    services = build_services(get_settings(), executor=inprocess_executor)
    try:
        with TestClient(create_app(services=services, maintenance=False), client=LOCAL_CLIENT) as client:
            local = client.post("/jobs", json={}).json()["id"]
            created = run("keys", "create", "owner")
            assert "1 job(s) submitted without a key (owner 'local') are hidden" in created.stderr
            key_id = created.stdout.strip().split("_")[1]
            secret = {"X-API-Key": created.stdout.strip()}
            assert client.get(f"/jobs/{local}", headers=secret).status_code == 404
            adopted = run("keys", "adopt", key_id, "--json")
            assert json.loads(adopted.stdout) == {"key": key_id, "from": "local", "jobs": 1}
            assert client.get(f"/jobs/{local}", headers=secret).json()["id"] == local

            revoked = run("keys", "revoke", key_id)
            assert "no active key is left: the server now refuses every request" in revoked.stderr
            assert client.get("/jobs").status_code == 401 and client.get("/jobs", headers=secret).status_code == 401
            second = run("keys", "create", "next")
            new_id = second.stdout.strip().split("_")[1]
            assert json.loads(run("keys", "adopt", new_id, "--from", key_id, "--json").stdout)["jobs"] == 1
            assert client.get(f"/jobs/{local}", headers={"X-API-Key": second.stdout.strip()}).status_code == 200
            refused = run("keys", "adopt", key_id)
            assert refused.exit_code != 0 and "is revoked" in refused.output
    finally:
        services.close()


@pytest.mark.parametrize("source", ["nobody"])
def test_adopting_from_an_unknown_owner_is_refused(env: dict[str, str], source: str) -> None:  # noqa: F811
    created = run("keys", "create", "owner")
    key_id = created.stdout.strip().split("_")[1]
    refused = run("keys", "adopt", key_id, "--from", source)
    assert refused.exit_code != 0 and "no key 'nobody'" in refused.output


def test_job_logs_and_errors_hold_no_absolute_server_path(
    client: TestClient, services: Services, scene_zip: bytes
) -> None:
    from api_schemas.jobs import JobStatus

    job_id = upload(client, scene_zip, {"num_depth": 16}).json()["id"]
    work = services.settings.resolved_work_dir.resolve()
    scratch = work / "jobs" / job_id
    services.store.log(job_id, "warning", f"read {scratch}/scene/images/00000001.png with {work}/cache/x.bin")
    services.store.claim(job_id, "w1", max_attempts=3, stale_after_seconds=10)
    services.store.finish(
        job_id,
        "w1",
        JobStatus.failed,
        retention_seconds=100,
        error=f"SceneError: {scratch}/scene/cams/00000001_cam.txt: bad; wrote {scratch}/out/points.ply",
    )
    job = client.get(f"/jobs/{job_id}").json()
    assert job["error"] == "SceneError: cams/00000001_cam.txt: bad; wrote results/points.ply"
    lines = [line["message"] for line in client.get(f"/jobs/{job_id}/log").json()["lines"]]
    assert "read images/00000001.png with …/x.bin" in lines
    assert not any(str(work) in text for text in [*lines, job["error"]])


def test_the_total_time_of_a_job_canceled_while_queued(
    client: TestClient, services: Services, scene_zip: bytes
) -> None:
    """Creation to cancel, not to whenever a worker later gets the job's message."""
    from datetime import timedelta

    from service.store.jobstore import ClaimOutcome, utcnow

    now = [utcnow()]
    services.store.clock = lambda: now[0]
    job_id = upload(client, scene_zip, {"num_depth": 16}).json()["id"]
    now[0] += timedelta(seconds=5)
    assert client.post(f"/jobs/{job_id}/cancel").json()["timings"]["total_seconds"] == 5.0
    now[0] += timedelta(seconds=139)
    claim = services.store.claim(job_id, "late-worker", max_attempts=3, stale_after_seconds=10)
    assert claim.outcome == ClaimOutcome.finished
    job = client.get(f"/jobs/{job_id}").json()
    assert job["status"] == "canceled" and job["timings"]["total_seconds"] == 5.0
