"""Chaos: N random ``kill -9`` of the worker (the whole worker, or its job process) and of the API
in the middle of jobs, against real PostgreSQL, Redis and Celery processes (``nr2 serve``,
``nr2 worker``). Every job must succeed; no stored view is recomputed; no artifact is duplicated;
every SHA-256 recorded matches the stored object and the download.

Marker ``chaos`` (``.ci/run`` runs it when time allows). ``NR2_CHAOS_TRIALS`` (default 8) and
``NR2_CHAOS_SEED`` (default 11) choose the trials; the table of trials, kill points and recovery
times is written to ``NR2_CHAOS_REPORT`` when set (docs/reliability.md holds a run's table).
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
from svc_helpers import pg_schema_url, scene_dir, scene_files, zip_bytes
from svc_stack import (
    REDIS_URL,
    VENV_BIN,
    WAIT_BUDGET,
    Process,
    free_port,
    process_env,
    redis_available,
    unique_queue,
    wait_for,
)

from service.settings import Settings
from service.storage import ObjectStorage
from service.store.db import Database
from service.store.jobstore import JobStore

pytestmark = pytest.mark.chaos

BUDGET = WAIT_BUDGET
VIEWS = 8
PARAMS = {"num_depth": 16, "max_dim": 64, "num_src": 2}
TARGETS = ("worker", "worker-child", "api", "worker+api")
"""What a trial kills: the whole worker (main process and pool), the worker's job process, the API,
or the API and the whole worker together (the new worker recovers the job with no API running)."""


@dataclass
class Trial:
    number: int
    target: str
    kill_at: int
    views_at_kill: int = 0
    recovery_seconds: float = 0.0
    attempts: int = 0
    job_seconds: float = 0.0


class Stack:
    """The API and one worker as processes; either can be killed and started again."""

    def __init__(self, env: dict[str, str], log_dir: Path, port: int) -> None:
        self.env, self.log_dir, self.port = env, log_dir, port
        self.url = f"http://127.0.0.1:{port}"
        self.starts = {"api": 0, "worker": 0}
        self.api = self.worker = None
        self.start_api()
        self.start_worker()

    def start_api(self) -> None:
        self.starts["api"] += 1
        argv = [str(VENV_BIN / "nr2"), "serve", "--port", str(self.port)]
        self.api = Process(f"api-{self.starts['api']}", argv, self.env, self.log_dir)
        wait_for(lambda: _answers(self.url + "/healthz"), BUDGET, "the API to start", processes=(self.api,))

    def start_worker(self) -> None:
        self.starts["worker"] += 1
        argv = [str(VENV_BIN / "nr2"), "worker"]
        self.worker = Process(f"worker-{self.starts['worker']}", argv, self.env, self.log_dir)
        wait_for(lambda: "ready" in self.worker.log(), BUDGET, "the worker to start", processes=(self.worker,))

    def kill(self, target: str, job_worker: str | None) -> None:
        if target in ("api", "worker+api"):
            os.kill(self.api.popen.pid, signal.SIGKILL)
            self.api.popen.wait(BUDGET)
        if target == "api":
            return
        if target in ("worker", "worker+api"):
            os.killpg(self.worker.popen.pid, signal.SIGKILL)  # the main process and its pool at once
            self.worker.popen.wait(BUDGET)
        else:
            assert job_worker is not None
            os.kill(int(job_worker.rsplit(":", 1)[1]), signal.SIGKILL)

    def stop(self) -> None:
        for process in (self.api, self.worker):
            if process is not None:
                process.stop()


def _answers(url: str) -> bool:
    try:
        return httpx.get(url, timeout=5).status_code == 200
    except httpx.HTTPError:
        return False


@pytest.fixture
def chaos_env(tmp_path: Path, pg_database: str, tiny_checkpoint: Path) -> dict[str, str]:
    if not redis_available():
        pytest.skip(f"Redis is not reachable at {REDIS_URL}")
    return process_env(
        {
            "NR2_DATABASE_URL": pg_schema_url(pg_database),
            "NR2_STORAGE_URL": (tmp_path / "objects").as_uri(),
            "NR2_DATA_DIR": str(tmp_path / "data"),
            "NR2_QUEUE": "celery",
            "NR2_BROKER_URL": REDIS_URL,
            "NR2_CELERY_QUEUE": unique_queue(),
            "NR2_CHECKPOINT": str(tiny_checkpoint),
            "NR2_DEVICE": "cpu",
            "NR2_TORCH_THREADS": "1",
            "NR2_HEARTBEAT_SECONDS": "0.5",
            "NR2_STALE_AFTER_SECONDS": "3",
            "NR2_RECONCILE_SECONDS": "1",
            "NR2_LOG_JSON": "false",
        }
    )


def _job_where(store: JobStore, job_id: str, condition):
    """A poll for :func:`wait_for`: the job row when ``condition(row)`` holds, else None."""
    return lambda: (lambda row: row if condition(row) else None)(store.get(job_id))


def run_trial(stack: Stack, store: JobStore, storage: ObjectStorage, archive: bytes, trial: Trial) -> None:
    """One job, one kill at ``trial.kill_at`` stored views, and every check on the finished job."""
    started = time.monotonic()
    params = json.dumps(PARAMS)
    response = httpx.post(stack.url + "/jobs", files={"scene": ("s.zip", archive)}, data={"params": params})
    assert response.status_code == 202, response.text
    job_id = response.json()["id"]
    label = f"trial {trial.number}: job {job_id}"
    row = wait_for(
        _job_where(store, job_id, lambda j: j.status == "running" and j.views_done >= trial.kill_at),
        BUDGET,
        f"{label} to store {trial.kill_at} views",
        interval=0.02,
        processes=(stack.worker,),
    )
    stored_before = {v.view_id: v.attempt for v in store.views(job_id)}
    trial.views_at_kill = len(stored_before)
    attempts = row.attempts
    stack.kill(trial.target, row.worker)
    killed_at = time.monotonic()
    if trial.target == "api":
        stack.start_api()  # the job ran on meanwhile
    else:
        if trial.target in ("worker", "worker+api"):
            stack.start_worker()
        wait_for(
            _job_where(
                store, job_id, lambda j: j.status == "succeeded" or (j.attempts > attempts and j.status == "running")
            ),
            BUDGET,
            f"{label} to run again after the kill",
        )
    trial.recovery_seconds = time.monotonic() - killed_at
    if trial.target == "worker+api":
        stack.start_api()  # only after the worker alone recovered the job
    final = wait_for(
        _job_where(store, job_id, lambda j: j.status in ("succeeded", "failed", "canceled")),
        BUDGET,
        f"{label} to finish",
        interval=0.1,
        processes=(stack.worker, stack.api),
    )
    trial.job_seconds = time.monotonic() - started
    trial.attempts = final.attempts
    assert final.status == "succeeded", (final.status, final.error)
    views = {v.view_id: v.attempt for v in store.views(job_id)}
    assert set(views) == set(range(VIEWS)), "a view is missing"
    assert all(views[v] == a for v, a in stored_before.items()), "a view stored before the kill was recomputed"
    artifacts = store.artifacts(job_id)
    keys = {a.key for a in artifacts}
    assert len(keys) == len(artifacts) and set(storage.list(f"jobs/{job_id}/output/")) == keys, "duplicated artifact"
    for artifact in artifacts:
        assert hashlib.sha256(storage.get_bytes(artifact.key)).hexdigest() == artifact.sha256, artifact.name
    downloaded = httpx.get(f"{stack.url}/jobs/{job_id}/depth/0", timeout=30).content
    depth = next(a for a in artifacts if a.name == "depths/00000000.pfm")
    assert hashlib.sha256(downloaded).hexdigest() == depth.sha256


def test_random_kills_lose_no_job_and_recompute_no_view(chaos_env: dict[str, str], tmp_path: Path) -> None:
    trials = int(os.environ.get("NR2_CHAOS_TRIALS", "8"))
    rng = random.Random(int(os.environ.get("NR2_CHAOS_SEED", "11")))
    settings = Settings(
        database_url=chaos_env["NR2_DATABASE_URL"], storage_url=chaos_env["NR2_STORAGE_URL"], auto_migrate=False
    )
    archive = zip_bytes(scene_files(scene_dir(tmp_path / "scene", views=VIEWS, size=(64, 48))))
    stack = Stack(chaos_env, tmp_path, free_port())
    db = Database(settings.resolved_database_url)
    store, storage = JobStore(db), ObjectStorage.from_settings(settings)
    results: list[Trial] = []
    try:
        for number in range(1, trials + 1):
            trial = Trial(number, rng.choice(TARGETS), rng.randint(1, VIEWS - 3))
            run_trial(stack, store, storage, archive, trial)
            results.append(trial)
    finally:
        stack.stop()
        db.dispose()
        _report(results, trials)
    assert len(results) == trials


def _report(results: list[Trial], trials: int) -> None:
    lines = [
        f"{len(results)} of {trials} trials passed ({VIEWS} views per job; heartbeat 0.5 s, stale after 3 s, "
        "reconcile every 1 s).",
        "",
        "| Trial | Killed (`kill -9`) | At view | Views stored at the kill | Recovery (s) | Attempts | Job (s) |",
        "|---|---|---|---|---|---|---|",
    ]
    what = {
        "worker": "whole worker (main + pool)",
        "worker-child": "worker's job process",
        "api": "API process",
        "worker+api": "API and whole worker (no API while it recovers)",
    }
    for t in results:
        lines.append(
            f"| {t.number} | {what[t.target]} | {t.kill_at} | {t.views_at_kill} | {t.recovery_seconds:.1f} | "
            f"{t.attempts} | {t.job_seconds:.1f} |"
        )
    text = "\n".join(lines) + "\n"
    print(text)
    target = os.environ.get("NR2_CHAOS_REPORT")
    if target:
        Path(target).write_text(text)
