"""Small parts: byte ranges, scene paths, depth conversions, JSON logs, settings, Celery config."""

from __future__ import annotations

import io
import json
import logging

import numpy as np
import pytest
from PIL import Image
from pydantic import ValidationError

from api_schemas.jobs import JobParams
from service.artifacts import ByteRange, array_to_npy, array_to_png16, parse_range
from service.errors import InvalidUpload, RangeNotSatisfiable
from service.logs import JobIdFilter, JsonFormatter, job_context
from service.settings import QueueKind, Settings
from service.uploads import check_magic, check_scene_path


@pytest.mark.parametrize(
    ("header", "expected"),
    [
        (None, None),
        ("bytes=0-9", ByteRange(0, 9)),
        ("bytes=5-", ByteRange(5, 99)),
        ("bytes=-10", ByteRange(90, 99)),
        ("bytes=-500", ByteRange(0, 99)),
        ("bytes=90-500", ByteRange(90, 99)),
        ("bytes=0-1,5-6", None),  # several ranges: the whole object
        ("items=0-1", None),
    ],
)
def test_parse_range(header: str | None, expected: ByteRange | None) -> None:
    assert parse_range(header, 100) == expected


@pytest.mark.parametrize("header", ["bytes=100-", "bytes=50-10", "bytes=-0"])
def test_unsatisfiable_ranges(header: str) -> None:
    with pytest.raises(RangeNotSatisfiable):
        parse_range(header, 100)


@pytest.mark.parametrize(
    "name",
    [
        "images/00000000.jpg",
        "images/00000012.PNG",
        "cams/00000001_cam.txt",
        "pair.txt",
        "./pair.txt",
        "gt_depths/00000003.pfm",
        "gt_points.ply",
    ],
)
def test_scene_paths_accepted(name: str) -> None:
    assert check_scene_path(name) == name.removeprefix("./")


@pytest.mark.parametrize(
    ("name", "fragment"),
    [
        ("../pair.txt", "'..'"),
        ("images/../../x.png", "'..'"),
        ("/pair.txt", "absolute"),
        ("c:/pair.txt", "absolute"),
        ("images\\00000000.png", "backslash"),
        ("images//00000000.png", "empty"),
        ("images/./00000000.png", "empty or '.'"),
        ("pair.txt\x00", "control"),
        ("images/0.gif", "not a file of an MVSNet scene"),
        ("images/sub/0.png", "not a file of an MVSNet scene"),
        ("images/.hidden.png", "not a file of an MVSNet scene"),
        ("cams/00000000.txt", "not a file of an MVSNet scene"),
        ("", "1 to 255"),
    ],
)
def test_scene_paths_refused(name: str, fragment: str) -> None:
    with pytest.raises(InvalidUpload, match=fragment.replace(".", r"\.").replace("(", r"\(")):
        check_scene_path(name)


def test_magic_bytes() -> None:
    check_magic("images/00000000.jpg", b"\xff\xd8\xff\xe0")
    check_magic("cams/00000000_cam.txt", b"anything")
    with pytest.raises(InvalidUpload, match="not a PNG image"):
        check_magic("images/00000000.png", b"\xff\xd8\xff")
    with pytest.raises(InvalidUpload, match="empty file"):
        check_magic("gt_points.ply", b"")


def test_depth_conversions_round_trip() -> None:
    depth = np.array([[1.0, 2.0], [0.0, 4.0]], dtype=np.float32)
    assert np.array_equal(np.load(io.BytesIO(array_to_npy(depth))), depth)
    png, lo, hi = array_to_png16(depth)
    pixels = np.asarray(Image.open(io.BytesIO(png))).astype(np.float64)
    assert (lo, hi) == (1.0, 4.0) and pixels[1, 0] == 0
    restored = lo + (pixels - 1) / 65534 * (hi - lo)
    assert np.allclose(restored[depth > 0], depth[depth > 0], atol=1e-4)


def test_json_logs_carry_the_job_id() -> None:
    stream = io.StringIO()
    handler = logging.StreamHandler(stream)
    handler.addFilter(JobIdFilter())
    handler.setFormatter(JsonFormatter())
    logger = logging.getLogger("nr2.test.logs")
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    try:
        with job_context("abc"):
            logger.info("inside %s", "job", extra={"views": 3})
        logger.info("outside")
    finally:
        logger.removeHandler(handler)
    inside, outside = (json.loads(line) for line in stream.getvalue().splitlines())
    assert inside["job_id"] == "abc" and inside["message"] == "inside job" and inside["views"] == 3
    assert outside["job_id"] is None and outside["level"] == "info"


def test_settings_from_the_environment(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    monkeypatch.setenv("NR2_QUEUE", "celery")
    monkeypatch.setenv("NR2_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("NR2_MAX_VIEWS", "12")
    settings = Settings()
    assert settings.queue == QueueKind.celery and settings.max_views == 12
    assert settings.resolved_database_url == f"sqlite:///{tmp_path / 'nr2.db'}"
    assert settings.resolved_storage_url == (tmp_path / "objects").resolve().as_uri()
    with pytest.raises(ValidationError, match="stale_after_seconds"):
        Settings(heartbeat_seconds=10, stale_after_seconds=5)
    with pytest.raises(ValidationError, match="max_file_bytes"):
        Settings(max_file_bytes=10, max_upload_bytes=5)


@pytest.mark.parametrize(
    ("url", "shown"),
    [
        ("redis://:s3cret@redis:6379/0", "redis://:***@redis:6379/0"),
        ("redis://nr2:s3cret@10.0.0.5:6379/1", "redis://nr2:***@10.0.0.5:6379/1"),
        ("redis://127.0.0.1:6379/0", "redis://127.0.0.1:6379/0"),
        ("rediss://user@host:6380/0", "rediss://user@host:6380/0"),
    ],
)
def test_urls_are_shown_without_their_password(url: str, shown: str) -> None:
    from service.settings import redacted_url

    assert redacted_url(url) == shown


def test_celery_is_configured_for_long_jobs(tmp_path) -> None:
    from service.queues import celery_config
    from worker.celery_app import make_celery

    settings = Settings(data_dir=tmp_path, visibility_timeout_seconds=7200, worker_max_tasks_per_child=5)
    config = celery_config(settings)
    assert config["task_acks_late"] and config["task_reject_on_worker_lost"]
    assert config["worker_prefetch_multiplier"] == 1 and config["accept_content"] == ["json"]
    assert config["broker_transport_options"]["visibility_timeout"] == 7200
    assert config["worker_max_tasks_per_child"] == 5 and config["task_ignore_result"]
    app = make_celery(settings)
    assert app.conf.task_serializer == "json" and "nr2.run_job" in app.tasks


def test_job_params_are_frozen_and_strict() -> None:
    params = JobParams(views=[3, 1])
    assert params.views == [1, 3]
    with pytest.raises(ValidationError):
        params.num_depth = 8  # type: ignore[misc]
    with pytest.raises(ValidationError, match="Extra inputs"):
        JobParams(depth=3)  # type: ignore[call-arg]


def test_docs_hold_the_current_settings_table() -> None:
    from pathlib import Path

    from service.settings import settings_markdown

    docs = (Path(__file__).resolve().parents[2] / "docs" / "SERVICE.md").read_text()
    assert settings_markdown() in docs, "docs/SERVICE.md is out of date; paste this table:\n" + settings_markdown()


def test_threads_per_job_shares_the_cores(monkeypatch) -> None:
    import os

    from worker.engine import threads_per_job

    monkeypatch.setattr(os, "cpu_count", lambda: 8)
    assert threads_per_job(None, 1) == 8
    assert threads_per_job(None, 3) == 2
    assert threads_per_job(None, 16) == 1
    assert threads_per_job(5, 3) == 5


def test_one_thread_policy_for_the_celery_child_and_the_in_process_executor(monkeypatch, tmp_path) -> None:
    import os

    import worker.inprocess
    from service.context import connect
    from worker.context import build_worker_context

    monkeypatch.setattr(os, "cpu_count", lambda: 8)
    built = []

    def recording(*args, **kwargs):
        built.append(build_worker_context(*args, **kwargs))
        return built[-1]

    monkeypatch.setattr(worker.inprocess, "build_worker_context", recording)
    settings = Settings(data_dir=tmp_path, inprocess_workers=4)
    db, store, storage = connect(settings)
    try:
        assert build_worker_context(settings, store, storage, jobs_at_once=1).engine.threads == 8  # a Celery child
        queue = worker.inprocess.inprocess_executor(settings, store, storage)
        queue.close()
        assert [c.engine.threads for c in built] == [2] and queue.starts_empty  # 4 jobs share the 8 cores
        pinned = settings.model_copy(update={"torch_threads": 3})
        assert build_worker_context(pinned, store, storage, jobs_at_once=4).engine.threads == 3
    finally:
        db.dispose()


def test_the_api_without_the_in_process_executor_asks_for_celery(tmp_path) -> None:
    from service.context import build_services
    from service.errors import ServiceConfigError

    with pytest.raises(ServiceConfigError, match="NR2_QUEUE=inprocess .* NR2_QUEUE=celery"):
        build_services(Settings(data_dir=tmp_path, queue=QueueKind.inprocess))


def test_engine_applies_its_thread_count(tmp_path) -> None:
    import torch

    from mvs.model import NR2Config, build_model
    from mvs.model.checkpoint import save_checkpoint
    from worker.engine import Engine

    save_checkpoint(tmp_path / "m.pt", build_model(NR2Config(block_size=4)))
    before = torch.get_num_threads()
    try:
        Engine(tmp_path / "m.pt", "cpu", threads=1).model()
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
