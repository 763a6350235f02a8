"""``docker-compose.yml`` kept valid and mirrored: the same api and worker processes, commands,
environment and health checks, started without containers against PostgreSQL, Redis and an
S3-protocol server (moto standing in for MinIO, with the bucket ``createbucket`` makes).

Mapping from compose to this machine: the hosts postgres, redis and minio become the local
PostgreSQL (a fresh schema), Redis (a test database and a queue of this test) and moto; the API
port becomes a free port on 127.0.0.1; /var/lib/nr2 becomes a temporary folder; the shipped
checkpoint becomes a tiny untrained one (for speed). Everything else is taken from the file.
"""

from __future__ import annotations

import hashlib
import json
import os
import shlex
import signal
import socket
import subprocess
from pathlib import Path

import httpx
import pytest
import yaml
from svc_helpers import pg_schema_url, scene_dir, scene_files, zip_bytes
from svc_stack import (
    REDIS_URL,
    VENV_BIN,
    WAIT_BUDGET,
    Process,
    free_port,
    http_ready,
    moto_s3,
    process_env,
    redis_available,
    unique_queue,
    wait_for,
)

from service.settings import Settings

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "docker-compose.yml"
PARAMS = {"num_depth": 32, "max_dim": 128, "num_src": 2}


def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def test_compose_file_is_consistent() -> None:
    spec = compose()
    services = spec["services"]
    assert {"api", "worker", "worker-gpu", "redis", "postgres", "minio", "createbucket"} <= set(services)
    settings_fields = set(Settings.model_fields)
    for name, service in services.items():
        if name != "createbucket":
            assert "healthcheck" in service, f"{name} has no health check"
        for dependency, condition in (service.get("depends_on") or {}).items():
            assert dependency in services, f"{name} depends on unknown service {dependency}"
            wanted = "service_completed_successfully" if dependency == "createbucket" else "service_healthy"
            assert condition["condition"] == wanted
        if "build" in service:
            assert (ROOT / service["build"]["dockerfile"]).is_file()
        for volume in service.get("volumes", []):
            assert volume.split(":", 1)[0] in spec["volumes"]
        for variable in service.get("environment", {}):
            if variable.startswith("NR2_"):
                field = variable.removeprefix("NR2_").lower()
                assert field in settings_fields, f"{name}: {variable} is not a setting (typo?)"
    for name in ("api", "worker"):
        Settings(
            **{
                k.removeprefix("NR2_").lower(): v
                for k, v in services[name]["environment"].items()
                if k.startswith("NR2_")
            }
        )
    assert services["api"]["command"][:2] == ["nr2", "serve"]
    assert services["worker"]["command"][:2] == ["nr2", "worker"]


def test_compose_config_validates_where_docker_compose_exists() -> None:
    try:
        out = subprocess.run(["docker", "compose", "version"], capture_output=True, text=True, timeout=20)
    except (FileNotFoundError, subprocess.TimeoutExpired):
        pytest.skip("docker is not installed")
    if out.returncode != 0:
        pytest.skip("docker compose is not available on this machine")
    result = subprocess.run(
        ["docker", "compose", "-f", str(COMPOSE), "config", "--quiet"], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr


def mirrored_env(
    service: dict, endpoint: str, database_url: str, queue: str, port: int, data: Path, checkpoint: Path
) -> dict[str, str]:
    env = {k: str(v) for k, v in service["environment"].items()}
    assert env["NR2_DATABASE_URL"].startswith("postgresql+psycopg2://") and "@postgres:" in env["NR2_DATABASE_URL"]
    assert env["NR2_BROKER_URL"].startswith("redis://redis:")
    assert env["NR2_S3_ENDPOINT"] == "http://minio:9000"
    env.update(
        {
            "NR2_DATABASE_URL": database_url,
            "NR2_BROKER_URL": REDIS_URL,
            "NR2_S3_ENDPOINT": endpoint,
            "NR2_S3_PUBLIC_ENDPOINT": endpoint,
            "NR2_CELERY_QUEUE": queue,
            "NR2_DATA_DIR": str(data),
            "NR2_CHECKPOINT": str(checkpoint),
            "NR2_HEARTBEAT_SECONDS": "0.5",
            "NR2_STALE_AFTER_SECONDS": "3",
            "NR2_RECONCILE_SECONDS": "1",
        }
    )
    if "NR2_PORT" in env:
        env.update({"NR2_PORT": str(port), "NR2_HOST": "127.0.0.1"})
    return env


def argv(command: list[str]) -> list[str]:
    return [str(VENV_BIN / command[0]), *command[1:]]


def healthcheck(service: dict, env: dict[str, str], port: int) -> int:
    """Run a compose health check here (``$$`` unescaped, the API port mapped)."""
    test = service["healthcheck"]["test"]
    if test[0] == "CMD":
        words = [w.replace(":8000/", f":{port}/") for w in test[1:]]
    else:
        words = ["sh", "-c", test[1].replace("$$", "$")]
    if words[0] in ("celery",):
        words[0] = str(VENV_BIN / "celery")
    elif words[0] == "sh":
        words[2] = words[2].replace("celery ", f"{shlex.quote(str(VENV_BIN / 'celery'))} ", 1)
    return subprocess.run(
        words, env=env | {"HOSTNAME": socket.gethostname()}, capture_output=True, timeout=60
    ).returncode


@pytest.mark.stack
def test_compose_stack_mirrored(tmp_path: Path, pg_database: str, tiny_checkpoint: Path) -> None:
    if not redis_available():
        pytest.skip(f"Redis is not reachable at {REDIS_URL}")
    services = compose()["services"]
    bucket = services["api"]["environment"]["NR2_STORAGE_URL"].removeprefix("s3://").split("/", 1)[0]
    assert f"local/{bucket}" in services["createbucket"]["command"][0]
    port = free_port()
    with moto_s3(bucket) as endpoint:
        common = (endpoint, pg_schema_url(pg_database), unique_queue(), port)
        api_env = mirrored_env(services["api"], *common, tmp_path / "api-data", tiny_checkpoint)
        worker_env = mirrored_env(services["worker"], *common, tmp_path / "worker-data", tiny_checkpoint)
        api = Process("api", argv(services["api"]["command"]), process_env(api_env), tmp_path)
        worker = Process("worker", argv(services["worker"]["command"]), process_env(worker_env), tmp_path)
        replacement = None
        try:
            base = f"http://127.0.0.1:{port}"
            wait_for(lambda: http_ready(f"{base}/readyz"), WAIT_BUDGET, "the API to be ready", 0.2, (api,))
            assert healthcheck(services["api"], api_env, port) == 0
            wait_for(lambda: "ready" in worker.log(), WAIT_BUDGET, "the worker to start", 0.2, (worker,))
            assert healthcheck(services["worker"], process_env(worker_env), port) == 0

            archive = zip_bytes(scene_files(scene_dir(tmp_path / "scene", views=8, size=(128, 96))))
            created = httpx.post(
                f"{base}/jobs", files={"scene": ("s.zip", archive)}, data={"params": json.dumps(PARAMS)}, timeout=30
            )
            assert created.status_code == 202, created.text
            job_id = created.json()["id"]

            # The whole worker container dies (main process and pool) in the middle of the job;
            # compose restarts it; the API's reconciler re-queues the stalled job.
            wait_for(
                lambda: httpx.get(f"{base}/jobs/{job_id}").json()["views_done"] >= 1,
                WAIT_BUDGET,
                "a stored view",
                0.02,
                (api, worker),
            )
            os.killpg(worker.popen.pid, signal.SIGKILL)
            done_before = httpx.get(f"{base}/jobs/{job_id}").json()["views_done"]
            replacement = Process(
                "worker-restarted", argv(services["worker"]["command"]), process_env(worker_env), tmp_path
            )
            job = wait_for(
                lambda: (lambda j: j if j["status"] in ("succeeded", "failed") else None)(
                    httpx.get(f"{base}/jobs/{job_id}").json()
                ),
                WAIT_BUDGET,
                "the job to finish after the worker restart",
                0.2,
                (api, replacement),
            )
            assert job["status"] == "succeeded", job["error"]
            assert job["attempts"] == 2 and job["views_done"] == 8
            log = [line["message"] for line in httpx.get(f"{base}/jobs/{job_id}/log").json()["lines"]]
            assert any("re-queued" in m for m in log), log
            assert any(f"restored {done_before}" in m or "restored" in m for m in log)

            redirect = httpx.get(f"{base}/jobs/{job_id}/depth/0")
            assert redirect.status_code == 307 and redirect.headers["location"].startswith(endpoint)
            data = httpx.get(redirect.headers["location"]).raise_for_status().content
            assert hashlib.sha256(data).hexdigest() == redirect.headers["x-content-sha256"]
            metrics = httpx.get(f"{base}/metrics").text
            assert 'nr2_jobs{status="succeeded"} 1.0' in metrics
        finally:
            for process in (api, worker, replacement):
                if process is not None:
                    process.stop()
