"""Fixtures of the service tests: isolated settings, databases (SQLite per test; PostgreSQL in a
fresh schema per test inside a database made for this run), a tiny untrained checkpoint, scenes
and archives, services with the fake queue, and an API client."""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import torch
from fastapi.testclient import TestClient
from svc_helpers import (
    LOCAL_CLIENT,
    FakeQueue,
    make_settings,
    pg_schema_url,
    scene_dir,
    scene_files,
    zip_bytes,
)

from mvs.pipeline import reconstruct
from service.api.app import create_app
from service.context import Services, build_services
from service.settings import Settings
from worker.engine import Engine
from worker.pipeline import WorkerContext, run_job

PG_ADMIN_URL = os.environ.get("NR2_TEST_PG_URL", "postgresql+psycopg2://postgres@127.0.0.1:5432/test")


# --------------------------------------------------------------------------- databases


def _pg_available() -> bool:
    from sqlalchemy import create_engine, text

    try:
        engine = create_engine(PG_ADMIN_URL, connect_args={"connect_timeout": 3})
        with engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        engine.dispose()
        return True
    except Exception:
        return False


@pytest.fixture(scope="session")
def pg_database() -> Iterator[str]:
    """A PostgreSQL database made for this test run (dropped at the end); its URL."""
    if not _pg_available():
        pytest.skip(f"PostgreSQL is not reachable at {PG_ADMIN_URL}")
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    name = f"nr2_test_{uuid.uuid4().hex[:10]}"
    admin = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    yield make_url(PG_ADMIN_URL).set(database=name).render_as_string(hide_password=False)
    with admin.connect() as conn:
        conn.execute(text(f"SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = '{name}'"))
        conn.execute(text(f'DROP DATABASE IF EXISTS "{name}"'))
    admin.dispose()


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """Each test using it runs once on a SQLite file of its own and once on a fresh PostgreSQL schema."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'jobs.db'}"
    return pg_schema_url(request.getfixturevalue("pg_database"))


# --------------------------------------------------------------------------- settings and services


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    return make_settings(tmp_path)


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained NR2-Net of a tiny config (fast on a CPU; its depths are meaningless)."""
    from mvs.model.checkpoint import save_checkpoint
    from mvs.model.config import NR2Config
    from mvs.model.nr2net import build_model

    torch.manual_seed(0)
    cfg = NR2Config(feature_channels=8, lstm_hidden=(4, 4, 4, 4, 4), gn_channels_per_group=4)
    path = tmp_path_factory.mktemp("checkpoint") / "tiny.pt"
    save_checkpoint(path, build_model(cfg), meta={"note": "untrained, tests only"})
    return path


@pytest.fixture
def engine(tiny_checkpoint: Path) -> Engine:
    """The real engine with the tiny network, fusing and measuring after the depth maps."""
    return Engine(tiny_checkpoint, "cpu", reconstruct=reconstruct)


@pytest.fixture
def fake_queue() -> FakeQueue:
    return FakeQueue()


@pytest.fixture
def services(settings: Settings, fake_queue: FakeQueue) -> Iterator[Services]:
    built = build_services(settings, queue=fake_queue)
    yield built
    built.close()


@pytest.fixture
def worker_ctx(services: Services, engine: Engine) -> WorkerContext:
    return WorkerContext(services.settings, services.store, services.storage, engine, worker_id="test-worker:1")


@pytest.fixture
def run_queued(fake_queue: FakeQueue, worker_ctx: WorkerContext) -> Callable[[], list[object]]:
    """Run every job the fake queue holds with the real worker pipeline; returns the outcomes."""

    def run() -> list[object]:
        return fake_queue.drain(lambda job_id, stop: run_job(job_id, worker_ctx, stop))

    return run


@pytest.fixture
def client(services: Services) -> Iterator[TestClient]:
    app = create_app(services=services, maintenance=False)
    with TestClient(app, client=LOCAL_CLIENT) as test_client:
        yield test_client


# --------------------------------------------------------------------------- scenes


@pytest.fixture
def scene(tmp_path: Path) -> Path:
    return scene_dir(tmp_path / "scene")


@pytest.fixture
def scene_zip(scene: Path) -> bytes:
    return zip_bytes(scene_files(scene))
