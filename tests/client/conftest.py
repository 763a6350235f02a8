"""Fixtures of the client tests: the real API served by uvicorn on a free local port, in a thread.

The service, its settings (SQLite and a file store in the test's folder), the fake queue, the
tiny checkpoint and the worker context are the fixtures of ``tests/service/conftest.py``, loaded
here by path: pytest shares a conftest's fixtures only with the tests below its folder, and these
tests must run against the same service the service tests use. Jobs run with the real worker
pipeline, on demand (:func:`run_queued`) or in a background thread (:func:`background_worker`).
"""

from __future__ import annotations

import importlib.util
import socket
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import uvicorn

from service.api.app import create_app
from service.context import Services
from worker.pipeline import WorkerContext, run_job

SERVICE_TESTS = Path(__file__).resolve().parents[1] / "service"
sys.path.insert(0, str(SERVICE_TESTS))
from svc_helpers import FakeQueue  # noqa: E402 - the service tests' folder is on the path from here

_spec = importlib.util.spec_from_file_location("service_test_fixtures", SERVICE_TESTS / "conftest.py")
assert _spec is not None and _spec.loader is not None
_service_fixtures = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_service_fixtures)

settings = _service_fixtures.settings
tiny_checkpoint = _service_fixtures.tiny_checkpoint
engine = _service_fixtures.engine
fake_queue = _service_fixtures.fake_queue
services = _service_fixtures.services
worker_ctx = _service_fixtures.worker_ctx
run_queued = _service_fixtures.run_queued
scene_dir = _service_fixtures.scene_dir


class LiveServer:
    """The API on ``url``; ``stop()`` shuts it down (the fixture does at the end)."""

    def __init__(self, services: Services) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.url = f"http://127.0.0.1:{self.sock.getsockname()[1]}"
        app = create_app(services=services, maintenance=False)
        self.server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on"))
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)

    def start(self) -> None:
        self.thread.start()
        deadline = time.monotonic() + 20
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("the test API server did not start")
            time.sleep(0.02)

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=10)
        self.sock.close()


@pytest.fixture
def live_server(services: Services) -> Iterator[LiveServer]:
    server = LiveServer(services)
    server.start()
    yield server
    server.stop()


@pytest.fixture
def background_worker(fake_queue: FakeQueue, worker_ctx: WorkerContext) -> Iterator[None]:
    """Runs every job the fake queue receives, in a thread, with the real worker pipeline."""
    stop = threading.Event()

    def loop() -> None:
        while not stop.is_set():
            if fake_queue.pending:
                fake_queue.run_next(lambda job_id, halt: run_job(job_id, worker_ctx, halt))
            else:
                time.sleep(0.02)

    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    yield
    stop.set()
    thread.join(timeout=60)


@pytest.fixture
def scene(tmp_path: Path) -> Path:
    """A valid 3-view scene (64x48 random images, ring cameras)."""
    return scene_dir(tmp_path / "scene")


@pytest.fixture
def state_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Where interrupted uploads are remembered, private to the test (also for the CLI)."""
    path = tmp_path / "upload-state"
    monkeypatch.setenv("NR2_CLIENT_STATE_DIR", str(path))
    return path
