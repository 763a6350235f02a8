"""Helpers of the service tests: scenes, archives, uploads and polling."""

from __future__ import annotations

import io
import json
import os
import tarfile
import threading
import time
import uuid
import zipfile
from collections import deque
from collections.abc import Callable
from pathlib import Path

from fastapi.testclient import TestClient
from scene_factory import write_scene

from service.errors import Unavailable
from service.settings import Settings
from worker.inprocess import Runner

LOCAL_CLIENT = ("127.0.0.1", 50000)
"""A client address on this machine (the TestClient default, "testclient", counts as remote)."""
SCENE_SIZE = (64, 48)
WAIT_BUDGET = float(os.environ.get("NR2_TEST_WAIT_SECONDS", "900"))
"""Seconds a wait for an event (a process ready, a status reached) may take before the test fails.
Waits return as soon as the event happens, so a large budget costs nothing on a fast machine and
holds on a loaded one."""


def make_settings(tmp_path: Path, **overrides: object) -> Settings:
    values: dict[str, object] = {
        "data_dir": tmp_path / "data",
        "database_url": f"sqlite:///{tmp_path / 'data' / 'nr2.db'}",
        "storage_url": (tmp_path / "objects").as_uri(),
        "work_dir": tmp_path / "work",
        "heartbeat_seconds": 0.2,
        "stale_after_seconds": 1.0,
        "reconcile_seconds": 3600.0,
        "sse_poll_seconds": 0.05,
        "max_upload_bytes": 4 * 1024 * 1024,
        "max_file_bytes": 1024 * 1024,
        "max_files": 50,
        "max_views": 8,
        "max_request_bytes": 64 * 1024,
        "device": "cpu",
        "log_json": True,
    }
    values.update(overrides)
    return Settings(**values)  # type: ignore[arg-type]


def pg_schema_url(database_url: str) -> str:
    """A fresh schema in the run's database; the URL puts it first on the search path."""
    from sqlalchemy import create_engine, text

    schema = f"t_{uuid.uuid4().hex[:12]}"
    engine = create_engine(database_url, isolation_level="AUTOCOMMIT")
    with engine.connect() as conn:
        conn.execute(text(f'CREATE SCHEMA "{schema}"'))
    engine.dispose()
    return f"{database_url}?options=-csearch_path%3D{schema}"


def scene_dir(root: Path, views: int = 3, size: tuple[int, int] = SCENE_SIZE, **kwargs: object) -> Path:
    """A small valid scene (random images, ring cameras)."""
    write_scene(root, num_views=views, size=size, num_src=2, **kwargs)  # type: ignore[arg-type]
    return root


def zip_bytes(files: dict[str, bytes], symlinks: dict[str, str] | None = None) -> bytes:
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name, data in files.items():
            archive.writestr(name, data)
        for name, target in (symlinks or {}).items():
            info = zipfile.ZipInfo(name)
            info.external_attr = 0o120777 << 16
            archive.writestr(info, target)
    return out.getvalue()


def tar_bytes(files: dict[str, bytes], mode: str = "w:gz", symlinks: dict[str, str] | None = None) -> bytes:
    out = io.BytesIO()
    with tarfile.open(fileobj=out, mode=mode) as archive:
        for name, data in files.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            archive.addfile(info, io.BytesIO(data))
        for name, target in (symlinks or {}).items():
            info = tarfile.TarInfo(name)
            info.type = tarfile.SYMTYPE
            info.linkname = target
            archive.addfile(info)
    return out.getvalue()


def scene_files(root: Path, prefix: str = "") -> dict[str, bytes]:
    """path -> bytes of every file of a scene folder."""
    return {prefix + p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def upload(
    client: TestClient,
    archive: bytes,
    params: dict | None = None,
    headers: dict | None = None,
    filename: str = "scene.zip",
):
    """POST /jobs with an archive."""
    data = {"params": json.dumps(params)} if params is not None else {}
    return client.post(
        "/jobs", files={"scene": (filename, archive, "application/zip")}, data=data, headers=headers or {}
    )


def wait_until(condition: Callable[[], bool], timeout: float = WAIT_BUDGET, interval: float = 0.05) -> None:
    """Poll until ``condition()`` holds; fail the test after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(interval)
    raise AssertionError(f"condition not met within {timeout} s")


class FakeQueue:
    """A queue for tests: ``enqueue`` records, :meth:`run_next` / :meth:`drain` run jobs on demand."""

    kind = "fake"
    starts_empty = False

    def __init__(self) -> None:
        self.pending: deque[str] = deque()
        self.enqueued: list[str] = []
        self.broken = False
        self.stop = threading.Event()
        self.worker_seen: float | None = 0.0
        """What :meth:`worker_seen_seconds_ago` answers (tests set it)."""

    def enqueue(self, job_id: str, delay_seconds: float = 0.0) -> None:
        if self.broken:
            raise Unavailable("the fake queue is broken (test setting)")
        self.pending.append(job_id)
        self.enqueued.append(job_id)

    def length(self) -> int | None:
        return len(self.pending)

    def ping(self) -> None:
        if self.broken:
            raise Unavailable("the fake queue is broken (test setting)")

    def worker_seen_seconds_ago(self) -> float | None:
        return self.worker_seen

    def close(self) -> None:
        self.stop.set()

    def run_next(self, runner: Runner) -> object:
        """Run the oldest pending job; returns the runner's result."""
        return runner(self.pending.popleft(), self.stop)

    def drain(self, runner: Runner) -> list[object]:
        """Run pending jobs (including ones enqueued while running) until none are left."""
        results = []
        while self.pending:
            results.append(self.run_next(runner))
        return results
