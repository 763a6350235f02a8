"""Submitting a scene: validate here, create the job, upload file by file (resuming), commit.

The upload is resumable at file granularity: the job id and the create request's
``Idempotency-Key`` are remembered (:mod:`nr2_client.upload_state`); a later submit of the same
scene to the same server with the same parameters asks the server which files it already holds
(``GET /jobs/{id}/files``) and sends only the missing or changed ones. Every file carries its
SHA-256, so the server refuses a damaged upload and the retry sends it again.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

from api_schemas.jobs import Job, JobParams, JobStatus, UploadLimits
from nr2_client.client import ByteCounter, Nr2Client
from nr2_client.errors import LimitExceeded, NotFoundError
from nr2_client.local_scene import LocalScene, SceneFile, open_scene
from nr2_client.upload_state import clear_state, load_state, new_state, save_state, state_path

Messages = Callable[[str], None]


@dataclass(frozen=True)
class UploadPlan:
    """What this run sends.

    Attributes:
        job_id: the job receiving the files.
        resumed: True when the job was created by an earlier, interrupted run.
        to_send: the files missing on the server (or different there).
        already: files the server already holds with the same checksum.
    """

    job_id: str
    resumed: bool
    to_send: list[SceneFile]
    already: int

    @property
    def bytes_to_send(self) -> int:
        return sum(f.size for f in self.to_send)


@dataclass(frozen=True)
class SubmitResult:
    """The committed job and what it took: the plan is None when an earlier run had committed it."""

    job: Job
    plan: UploadPlan | None
    views: int
    selected: int
    left_out: list[str]


def check_limits(scene: LocalScene, limits: UploadLimits) -> None:
    """Refuse, before sending anything, a scene the server would refuse for its size.

    Raises:
        LimitExceeded: naming the limit and the scene's value.
    """
    problems = []
    if len(scene.files) > limits.max_files:
        problems.append(f"{len(scene.files)} files (the server accepts {limits.max_files})")
    if scene.total_bytes > limits.max_upload_bytes:
        problems.append(f"{scene.total_bytes} bytes (the server accepts {limits.max_upload_bytes})")
    if scene.views > limits.max_views:
        problems.append(f"{scene.views} views (the server accepts {limits.max_views})")
    big = [f for f in scene.files if f.size > limits.max_file_bytes]
    if big:
        problems.append(
            f"{len(big)} file(s) above {limits.max_file_bytes} bytes, e.g. {big[0].path} ({big[0].size} bytes)"
        )
    if problems:
        raise LimitExceeded(f"{scene.source}: the scene has " + "; ".join(problems) + "; nothing was sent")


def _plan(
    client: Nr2Client, scene: LocalScene, params: JobParams, resume: bool, say: Messages
) -> tuple[UploadPlan | None, Job | None, Path]:
    """The job to fill and the files to send; or, when an earlier run committed the job, that job."""
    config = client.config
    path = state_path(config.state_dir, config.server, scene.source, params)
    state = load_state(path) if resume else None
    if state is not None and state.job_id is not None:
        try:
            job = client.get_job(state.job_id)
        except NotFoundError:
            say(f"the interrupted upload's job {state.job_id} is gone from the server; starting over")
            job = None
        if job is not None and job.status == JobStatus.uploading:
            remote = {f.path: f.sha256 for f in client.list_files(job.id)}
            local = {f.path for f in scene.files}
            stray = sorted(set(remote) - local)
            if not stray:
                to_send = [f for f in scene.files if remote.get(f.path) != f.sha256]
                return UploadPlan(job.id, True, to_send, len(scene.files) - len(to_send)), None, path
            say(f"job {job.id} holds files this scene no longer has ({', '.join(stray[:3])}); starting a new job")
            client.cancel(job.id)
        elif job is not None and job.status in (JobStatus.queued, JobStatus.running, JobStatus.succeeded):
            clear_state(path)
            return None, job, path
        state = None
    if state is None:
        state = new_state(config.server, scene.source, params)
        save_state(path, state)  # before the create: a lost answer is recovered by the key
    job = client.create_job(params, idempotency_key=state.idempotency_key)
    if job.status in (JobStatus.failed, JobStatus.canceled):  # the key's job is over: a new key, a new job
        state = new_state(config.server, scene.source, params)
        save_state(path, state)
        job = client.create_job(params, idempotency_key=state.idempotency_key)
    state.job_id = job.id
    save_state(path, state)
    if job.status != JobStatus.uploading:  # the key's first request had already gone further
        clear_state(path)
        return None, job, path
    remote = {f.path: f.sha256 for f in client.list_files(job.id)}
    to_send = [f for f in scene.files if remote.get(f.path) != f.sha256]
    return UploadPlan(job.id, bool(remote), to_send, len(scene.files) - len(to_send)), None, path


def upload_files(
    client: Nr2Client, job_id: str, files: list[SceneFile], on_bytes: ByteCounter | None = None, workers: int = 4
) -> None:
    """Send files in parallel (``workers`` at a time); the first failure stops the rest and is raised."""
    lock = threading.Lock()

    def counted(n: int) -> None:
        if on_bytes is not None:
            with lock:
                on_bytes(n)

    if not files:
        return
    with ThreadPoolExecutor(max_workers=max(1, workers), thread_name_prefix="nr2-upload") as pool:
        futures = [pool.submit(client.upload_file, job_id, f.path, f.local, f.sha256, counted) for f in files]
        done, pending = wait(futures, return_when=FIRST_EXCEPTION)
        for future in pending:
            future.cancel()
        for future in futures:
            if future.done() and not future.cancelled() and future.exception() is not None:
                raise future.exception()  # type: ignore[misc]


def submit_scene(
    client: Nr2Client,
    source: str | Path,
    params: JobParams,
    *,
    resume: bool = True,
    workers: int = 4,
    on_plan: Callable[[UploadPlan], None] | None = None,
    on_bytes: ByteCounter | None = None,
    on_message: Messages | None = None,
    work_dir: Path | None = None,
) -> SubmitResult:
    """Validate a scene folder or archive here, upload it (resuming an interrupted upload) and commit.

    Args:
        client: the server's client.
        source: a scene folder or a zip/tar archive of one.
        params: the job parameters.
        resume: continue an interrupted upload of the same scene, server and parameters.
        workers: files sent in parallel.
        on_plan: told what will be sent, before the first byte (to size a progress bar).
        on_bytes: told the bytes sent.
        on_message: told things worth a line on the terminal.
        work_dir: where to unpack an archive.

    Raises:
        SceneError, CameraError: the local validation failed (nothing was sent).
        LimitExceeded: the scene is larger than the server accepts (nothing was sent).
        ApiError, ServerUnreachable: the server refused or could not be reached; a later submit resumes.
    """
    say = on_message or (lambda _: None)
    with open_scene(source, params.views, work_dir) as scene:
        if scene.left_out:
            shown = ", ".join(scene.left_out[:5]) + (" ..." if len(scene.left_out) > 5 else "")
            say(f"not sent ({len(scene.left_out)} file(s) that are not part of a scene): {shown}")
        check_limits(scene, client.options().limits)
        plan, committed, path = _plan(client, scene, params, resume, say)
        if committed is not None:
            say(f"this scene was already submitted as job {committed.id} ({committed.status})")
            return SubmitResult(committed, None, scene.views, scene.selected, scene.left_out)
        assert plan is not None
        if plan.resumed:
            say(f"resuming the upload of job {plan.job_id}: {plan.already} of {len(scene.files)} files already sent")
        if on_plan is not None:
            on_plan(plan)
        upload_files(client, plan.job_id, plan.to_send, on_bytes, workers)
        job = client.commit(plan.job_id)
        clear_state(path)
        return SubmitResult(job, plan, scene.views, scene.selected, scene.left_out)
