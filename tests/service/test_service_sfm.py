"""Photos without cameras through the service: the in-process queue (the embedded default) runs the
``sfm`` stage, then depth and fusion; photos that cannot be registered fail the job with the reason.

The photos are a small synthetic scene (``mvs.synth``) whose cameras are not sent.
"""

from __future__ import annotations

import io
import json
import threading
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image
from svc_helpers import LOCAL_CLIENT, make_settings, upload, wait_until, zip_bytes

from api_schemas.jobs import JobStatus
from mvs.synth import generate_scene
from service.api.app import create_app
from service.store.jobstore import ClaimOutcome
from worker.inprocess import inprocess_executor
from worker.pipeline import run_job

pytest.importorskip("pycolmap")

PARAMS = {"num_depth": 16, "max_dim": 64, "sfm_max_dim": 640}
VIEWS = 6


@pytest.fixture(scope="module")
def photos_zip(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    """The images of a synthetic scene only, renamed like a camera's files, as a zip."""
    truth = generate_scene(tmp_path_factory.mktemp("truth") / "scene", 3, kind="object", views=VIEWS, size=(480, 384))
    files = {}
    for k, path in enumerate(sorted((truth / "images").iterdir())):
        buffer = io.BytesIO()
        with Image.open(path) as im:
            im.convert("RGB").save(buffer, format="JPEG", quality=92)
        files[f"holiday/images/IMG_{k:04d}.JPG"] = buffer.getvalue()
    return zip_bytes(files)


def _finish(client: TestClient, job_id: str, timeout: float) -> tuple[dict, list[str]]:
    stages: list[str] = []

    def done() -> bool:
        job = client.get(f"/jobs/{job_id}").json()
        stages.append(job["stage"])
        return job["status"] in ("succeeded", "failed", "canceled")

    wait_until(done, timeout=timeout, interval=0.05)
    return client.get(f"/jobs/{job_id}").json(), stages


def test_photos_only_job_runs_sfm_then_depth_and_fusion(tmp_path: Path, tiny_checkpoint: Path, photos_zip) -> None:
    settings = make_settings(tmp_path, checkpoint=tiny_checkpoint)
    with TestClient(
        create_app(settings, maintenance=False, executor=inprocess_executor), client=LOCAL_CLIENT
    ) as client:
        created = upload(client, photos_zip, PARAMS)
        assert created.status_code == 202, created.text
        assert created.json()["input"]["views"] == VIEWS
        job, stages = _finish(client, created.json()["id"], timeout=300)
        assert job["status"] == "succeeded", job["error"]
        sfm = job["sfm"]
        assert sfm["step"] == "done" and sfm["photos"] == VIEWS and sfm["registered"] == VIEWS
        assert sfm["features_done"] == VIEWS and sfm["verified_pairs"] >= VIEWS - 1 and sfm["unregistered"] == []
        assert job["views_total"] == VIEWS and job["views_done"] == VIEWS
        assert job["timings"]["sfm_seconds"] > 0 and job["timings"]["depth_seconds"] > 0
        # the stages seen while polling never go back: sfm before depth before fusion
        order = ["queued", "prepare", "sfm", "depth", "fusion", "metrics", "store", "done"]
        seen = [s for k, s in enumerate(stages) if k == 0 or s != stages[k - 1]]
        assert [order.index(s) for s in seen] == sorted(order.index(s) for s in seen)

        log = [line["message"] for line in client.get(f"/jobs/{job['id']}/log").json()["lines"]]
        text = "\n".join(log)
        assert "structure from motion on 6 photos" in text
        assert f"features: {VIEWS} of {VIEWS} photos" in text
        assert "photo pairs share verified matches" in text
        assert f"structure from motion: {VIEWS} of {VIEWS} photos registered" in text
        names = {a["name"] for a in client.get(f"/jobs/{job['id']}/artifacts").json()["items"]}
        assert {"sfm/sfm.json", "sfm/pair.txt", "sfm/sparse/points3D.bin", "points.ply"} <= names
        assert sum(n.startswith("depths/") for n in names) == VIEWS

        # the event stream of the finished job replays the sfm progress and log lines
        with client.stream("GET", f"/jobs/{job['id']}/events") as response:
            stream = "".join(response.iter_text())
        blocks = [b for b in stream.split("\n\n") if b.startswith("event:")]
        progress = [json.loads(b.split("data: ", 1)[1]) for b in blocks if b.startswith("event: progress")]
        assert progress[-1]["sfm"]["registered"] == VIEWS
        assert any("photos registered" in b for b in blocks if b.startswith("event: log"))


def test_unregistrable_photos_fail_with_the_reason(tmp_path: Path, tiny_checkpoint: Path) -> None:
    rng = np.random.default_rng(5)
    files = {}
    for k in range(4):
        buffer = io.BytesIO()
        Image.fromarray(rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)).save(buffer, format="PNG")
        files[f"images/noise_{k}.png"] = buffer.getvalue()
    settings = make_settings(tmp_path, checkpoint=tiny_checkpoint)
    with TestClient(
        create_app(settings, maintenance=False, executor=inprocess_executor), client=LOCAL_CLIENT
    ) as client:
        created = upload(client, zip_bytes(files), PARAMS)
        assert created.status_code == 202, created.text
        job, stages = _finish(client, created.json()["id"], timeout=120)
    assert job["status"] == "failed" and "sfm" in stages
    assert job["error"].startswith("SfmError: structure from motion registered fewer than 3 of 4 photos")
    assert all(f"noise_{k}.png" in job["error"] for k in range(4))
    assert "add such photos or drop unrelated ones" in job["error"]


def test_photo_scene_refused_at_submit_when_it_cannot_work(client: TestClient) -> None:
    one = io.BytesIO()
    Image.new("RGB", (32, 24)).save(one, format="PNG")
    two = {"images/a.png": one.getvalue(), "images/b.png": one.getvalue()}
    response = upload(client, zip_bytes(two), {})
    assert response.status_code == 422 and "found 2 JPEG/PNG photo(s)" in response.json()["detail"]
    three = two | {"images/c.png": one.getvalue()}
    response = upload(client, zip_bytes(three), {"views": [0, 1]})
    assert response.status_code == 422 and "view ids are given after structure from motion" in response.text
    response = upload(client, zip_bytes(three | {"gt_points.ply": b"ply\n"}), {})
    assert response.status_code == 422 and "may hold only photos in images/" in response.json()["detail"]


class _StopOnceSfmIsStored(threading.Event):
    """The worker's shutdown signal, raised as soon as the job's SfM scene is stored: the process is
    told to stop during the depth stage, after structure from motion."""

    def __init__(self, store, job_id: str) -> None:
        super().__init__()
        self.store, self.job_id = store, job_id

    def is_set(self) -> bool:
        return super().is_set() or any(a.name == "sfm/sfm.json" for a in self.store.artifacts(self.job_id))


def test_a_resumed_photos_job_restores_its_cameras_instead_of_running_sfm_again(
    client: TestClient, services, worker_ctx, photos_zip
) -> None:
    job_id = upload(client, photos_zip, PARAMS).json()["id"]
    assert run_job(job_id, worker_ctx, _StopOnceSfmIsStored(services.store, job_id)) == ClaimOutcome.busy
    assert services.store.get(job_id).status == JobStatus.queued
    cams_key = services.store.artifact(job_id, "sfm/cams/00000000_cam.txt").key
    cameras = services.storage.get_bytes(cams_key)
    assert run_job(job_id, worker_ctx, threading.Event()) == JobStatus.succeeded
    log = [row.message for row in services.store.logs(job_id, 0, 1000)]
    assert sum("structure from motion on 6 photos" in line for line in log) == 1
    assert any("restoring the cameras an earlier attempt made" in line for line in log)
    assert services.storage.get_bytes(cams_key) == cameras
    job = client.get(f"/jobs/{job_id}").json()
    assert job["status"] == "succeeded" and job["views_done"] == VIEWS and job["sfm"]["registered"] == VIEWS
