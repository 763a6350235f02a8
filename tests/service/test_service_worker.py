"""The worker pipeline as a plain function: run twice, resumed after a death without recomputing
stored views, attempts exhausted, out of memory, engine refusals, bugs, shutdown, cancel."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from svc_helpers import FakeQueue, upload

from api_schemas.jobs import JobParams, JobStatus
from service.context import Services
from service.store.jobstore import ClaimOutcome
from worker.engine import Engine, to_reconstruct_params
from worker.pipeline import WorkerContext, run_job

PARAMS = {"num_depth": 16, "max_dim": 64}


class WorkerDied(BaseException):
    """Stands for the death of the worker process: nothing in the pipeline may catch it."""


class Recording:
    """Wraps the real ``mvs.pipeline.reconstruct``: records the views it computes, and can die,
    raise or ask for a stop after a given number of computed views."""

    def __init__(self, after: int | None = None, action: Callable[[], None] | None = None) -> None:
        self.after = after
        self.action = action
        self.computed: list[int] = []

    def __call__(self, *args, progress, **kwargs):
        from mvs.pipeline import reconstruct

        def relay(event) -> None:
            progress(event)
            if event.view_id is not None:
                self.computed.append(event.view_id)
                if self.after is not None and len(self.computed) == self.after and self.action is not None:
                    self.action()

        return reconstruct(*args, progress=relay, **kwargs)


def die() -> None:
    raise WorkerDied


def context(services: Services, checkpoint: Path, reconstruct, worker_id: str) -> WorkerContext:
    return WorkerContext(
        services.settings,
        services.store,
        services.storage,
        Engine(checkpoint, "cpu", reconstruct=reconstruct),
        worker_id=worker_id,
    )


@pytest.fixture
def job_id(client, scene_zip: bytes, fake_queue: FakeQueue) -> str:
    response = upload(client, scene_zip, PARAMS)
    assert response.status_code == 202, response.text
    fake_queue.pending.clear()
    return response.json()["id"]


def test_running_a_job_twice_changes_nothing(services: Services, job_id: str, worker_ctx: WorkerContext) -> None:
    assert run_job(job_id, worker_ctx) == JobStatus.succeeded
    before = (
        [(a.name, a.sha256, a.attempt) for a in services.store.artifacts(job_id)],
        services.store.get(job_id).version,
        sorted(services.storage.list(f"jobs/{job_id}/")),
    )
    assert run_job(job_id, worker_ctx) == ClaimOutcome.finished
    after = (
        [(a.name, a.sha256, a.attempt) for a in services.store.artifacts(job_id)],
        services.store.get(job_id).version,
        sorted(services.storage.list(f"jobs/{job_id}/")),
    )
    assert after == before
    assert not (worker_ctx.work_dir / job_id).exists()


def test_the_model_is_loaded_once_per_worker_process(
    client, scene_zip: bytes, fake_queue: FakeQueue, worker_ctx: WorkerContext, monkeypatch: pytest.MonkeyPatch
) -> None:
    import mvs.pipeline

    loads: list[object] = []
    real = mvs.pipeline.load_engine_model

    def counting(checkpoint):  # the real loader, counted
        loads.append(checkpoint)
        return real(checkpoint)

    monkeypatch.setattr(mvs.pipeline, "load_engine_model", counting)
    assert not worker_ctx.engine.loaded
    ids = [upload(client, scene_zip, PARAMS).json()["id"] for _ in range(2)]
    fake_queue.pending.clear()
    model = None
    for job_id in ids:
        assert run_job(job_id, worker_ctx) == JobStatus.succeeded
        model = model or worker_ctx.engine.model()
        assert worker_ctx.engine.model() is model
    assert len(loads) == 1


def test_resumed_job_skips_the_views_already_stored(services: Services, job_id: str, tiny_checkpoint: Path) -> None:
    first = Recording(after=1, action=die)
    with pytest.raises(WorkerDied):
        run_job(job_id, context(services, tiny_checkpoint, first, "host:1"))
    job = services.store.get(job_id)
    assert job.status == JobStatus.running and job.views_done == 1 and first.computed == [0]
    stored = {a.name: a.sha256 for a in services.store.artifacts(job_id)}
    assert "depths/00000000.pfm" in stored

    # A second delivery while the dead worker's heartbeat still looks fresh must wait.
    second = Recording()
    ctx = context(services, tiny_checkpoint, second, "host:2")
    assert run_job(job_id, ctx) == ClaimOutcome.busy
    time.sleep(services.settings.stale_after_seconds + 0.2)
    assert run_job(job_id, ctx) == JobStatus.succeeded
    assert second.computed == [1, 2], "a view stored by the first attempt was computed again"
    job = services.store.get(job_id)
    assert (job.status, job.attempts, job.views_done, job.percent) == (JobStatus.succeeded, 2, 3, 100.0)
    artifacts = {a.name: a for a in services.store.artifacts(job_id)}
    assert artifacts["depths/00000000.pfm"].attempt == 1
    assert artifacts["depths/00000000.pfm"].sha256 == stored["depths/00000000.pfm"]
    assert artifacts["depths/00000002.pfm"].attempt == 2
    assert [v.attempt for v in services.store.views(job_id)] == [1, 2, 2]
    log = [line.message for line in services.store.logs(job_id, 0, 100)]
    assert any("stopped answering" in m for m in log)
    assert any("restored 1 view(s) stored earlier, not recomputed: 0" in m for m in log)


def test_a_job_that_keeps_killing_its_worker_fails(services: Services, job_id: str, tiny_checkpoint: Path) -> None:
    attempts = services.settings.max_attempts
    for n in range(attempts):
        with pytest.raises(WorkerDied):
            run_job(job_id, context(services, tiny_checkpoint, Recording(after=1, action=die), f"host:{n}"))
        time.sleep(services.settings.stale_after_seconds + 0.1)
    final = Recording()
    assert run_job(job_id, context(services, tiny_checkpoint, final, "host:last")) == ClaimOutcome.finished
    job = services.store.get(job_id)
    assert job.status == JobStatus.failed and job.attempts == attempts and final.computed == []
    assert f"started {attempts} times" in job.error and "smaller max_dim" in job.error


def test_out_of_memory_fails_the_job_with_advice(services: Services, job_id: str, tiny_checkpoint: Path) -> None:
    def oom() -> None:
        raise torch.cuda.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")

    assert run_job(job_id, context(services, tiny_checkpoint, Recording(1, oom), "w")) == JobStatus.failed
    job = services.store.get(job_id)
    assert job.error.startswith("out of memory after 1 of 3 views (max_dim=64, num_depth=16")
    assert "smaller max_dim or num_depth" in job.error


def test_host_memory_error_too(services: Services, job_id: str, tiny_checkpoint: Path) -> None:
    def no_memory() -> None:
        raise MemoryError

    assert run_job(job_id, context(services, tiny_checkpoint, Recording(2, no_memory), "w")) == JobStatus.failed
    assert services.store.get(job_id).error.startswith("out of memory after 2 of 3 views")


def test_unexpected_errors_fail_the_job_not_the_worker(services: Services, job_id: str, tiny_checkpoint: Path) -> None:
    def bug() -> None:
        raise ValueError("boom")

    assert run_job(job_id, context(services, tiny_checkpoint, Recording(1, bug), "w")) == JobStatus.failed
    assert services.store.get(job_id).error.startswith("internal error (ValueError: boom)")


def test_parameters_the_engine_refuses_fail_readably(
    client, services: Services, scene_zip: bytes, worker_ctx: WorkerContext, fake_queue: FakeQueue
) -> None:
    job_id = upload(client, scene_zip, PARAMS | {"precision": "fp16"}).json()["id"]
    if torch.cuda.is_available():
        pytest.skip("fp16 is valid on this machine")
    assert run_job(job_id, worker_ctx) == JobStatus.failed
    error = services.store.get(job_id).error
    assert error.startswith("ConfigError:") and "fp16" in error


def test_damaged_input_in_the_storage_is_detected(services: Services, job_id: str, worker_ctx: WorkerContext) -> None:
    services.storage.put_bytes(f"jobs/{job_id}/input/pair.txt", b"3\n")
    assert run_job(job_id, worker_ctx) == JobStatus.failed
    assert "input file pair.txt changed in the storage" in services.store.get(job_id).error


def test_shutdown_hands_the_job_back_and_it_resumes(services: Services, job_id: str, tiny_checkpoint: Path) -> None:
    stop = threading.Event()
    first = Recording(after=1, action=stop.set)
    assert run_job(job_id, context(services, tiny_checkpoint, first, "w1"), stop) == ClaimOutcome.busy
    job = services.store.get(job_id)
    assert (job.status, job.attempts, job.views_done) == (JobStatus.queued, 0, 1)
    second = Recording()
    assert run_job(job_id, context(services, tiny_checkpoint, second, "w2")) == JobStatus.succeeded
    assert second.computed == [1, 2] and services.store.get(job_id).attempts == 1


def test_cancel_is_checked_between_views(services: Services, job_id: str, tiny_checkpoint: Path) -> None:
    def cancel() -> None:
        services.store.request_cancel(job_id, "local", retention_seconds=60)

    recording = Recording(after=2, action=cancel)
    assert run_job(job_id, context(services, tiny_checkpoint, recording, "w")) == JobStatus.canceled
    job = services.store.get(job_id)
    assert job.status == JobStatus.canceled and recording.computed == [0, 1] and job.views_done == 2


def test_fusion_modes_have_one_list() -> None:
    """The API's fusion modes are the engine's: each one the API accepts, the engine runs."""
    from typing import get_args

    from api_schemas.jobs import FUSION_MODES, FusionMode
    from api_schemas.metrics import FusionSettings
    from mvs import fusion, params

    assert FUSION_MODES == ("nr2", "d2hc", "fixed") == get_args(FusionMode)
    assert FUSION_MODES is params.FUSION_MODES is fusion.FUSION_MODES  # one list, not copies
    assert FusionMode is params.FusionMode is fusion.FusionMode
    assert get_args(FusionSettings.model_fields["mode"].annotation) == FUSION_MODES
    assert JobParams.model_json_schema()["properties"]["fusion"]["enum"] == list(FUSION_MODES)


def test_api_parameters_map_onto_the_engine() -> None:
    from api_schemas.jobs import FUSION_MODES

    for fusion in FUSION_MODES:
        for precision in ("auto", "fp32", "bf16", "fp16"):
            params = JobParams(fusion=fusion, precision=precision, views=[2, 0], num_depth=8, max_dim=64, num_src=10)
            engine = to_reconstruct_params(params, "cpu")
            assert (engine.fusion, engine.precision, engine.views, engine.device) == (fusion, precision, (0, 2), "cpu")
    defaults = to_reconstruct_params(JobParams(), "auto")
    assert (defaults.num_depth, defaults.max_dim, defaults.num_src, defaults.views) == (256, 640, 4, None)
