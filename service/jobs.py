"""What the API does with jobs. Routers parse the request and call these functions; these call the
store, the storage, the scene validation of the engine and the queue.

Order of effects on creation: validate everything, write the input files, create the job row and
commit the transaction, then enqueue. A failed enqueue leaves a ``queued`` job that the reconciler
(``service.reconcile``) hands to the queue later, so no job is ever lost between two systems.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import uuid
from collections.abc import AsyncIterator
from datetime import datetime
from functools import partial
from pathlib import Path

from anyio import to_thread
from pydantic import ValidationError

from api_schemas.jobs import (
    Artifact,
    Job,
    JobInput,
    JobPage,
    JobParams,
    JobStage,
    JobStatus,
    JobTimings,
    LogLine,
    LogPage,
    SfmStatus,
    UploadedFile,
)
from mvs.io.layout import view_names
from service.context import Services
from service.errors import Conflict, InvalidRequest, InvalidScene, InvalidUpload, NotFound, Unavailable
from service.logs import job_context
from service.scene_checks import check_cameras_fit_images, check_gt_depths, check_image_headers, check_view_files
from service.settings import Settings
from service.storage import input_key, job_prefix, pending_key
from service.store.jobstore import FileEntry, utcnow
from service.store.tables import ArtifactRow, JobRow
from service.uploads import (
    UploadLimits,
    check_scene_path,
    extract_archive,
    parse_params_json,
    receive_file,
    receive_form,
)

log = logging.getLogger(__name__)

MAX_IDEMPOTENCY_KEY = 255


# --------------------------------------------------------------------------- views of a job


def job_view(row: JobRow, fusion_seconds_per_view: float | None = None, now: datetime | None = None) -> Job:
    """The API's view of a job row, with the ETA from the measured view times.

    Args:
        row: the job.
        fusion_seconds_per_view: fusion + metrics + store seconds per view of recent jobs
            (``JobStore.fusion_seconds_per_view``), for the part of the ETA after the depth maps.
        now: the time the ETA is computed for (default: now).
    """
    timings = JobTimings.model_validate(row.timings or {})
    status = JobStatus(row.status)
    return Job(
        id=row.id,
        status=status,
        stage=JobStage(row.stage),
        params=JobParams.model_validate(row.params),
        views_total=row.views_total,
        views_done=row.views_done,
        percent=100.0 if status == JobStatus.succeeded else row.percent,
        eta_seconds=_eta(row, timings, fusion_seconds_per_view, now or utcnow()),
        error=row.error,
        cancel_requested=row.cancel_requested,
        attempts=row.attempts,
        input=JobInput(files=row.input_files, bytes=row.input_bytes, views=row.input_views),
        timings=timings,
        sfm=SfmStatus.model_validate(row.timings["sfm"]) if (row.timings or {}).get("sfm") else None,
        created_at=row.created_at,
        updated_at=row.updated_at,
        committed_at=row.committed_at,
        started_at=row.started_at,
        finished_at=row.finished_at,
        expires_at=row.expires_at,
    )


def _eta(row: JobRow, timings: JobTimings, fusion_seconds_per_view: float | None, now: datetime) -> float | None:
    """Seconds to the end of a running job; None while nothing has been measured.

    Depth stage: the remaining views times the mean measured view time, less the time the view
    in progress has already run (since the last update of the job, at most one view time, so the
    estimate counts down between two views), plus the fusion, metrics and store time per view
    that recent jobs needed, for every view. Later stages: that last part alone.
    """
    if row.status == JobStatus.succeeded:
        return 0.0
    if row.status != JobStatus.running or row.views_total <= 0:
        return None
    tail = (fusion_seconds_per_view or 0.0) * row.views_total
    if row.stage in (JobStage.fusion, JobStage.metrics, JobStage.store):
        return round(tail, 1) if fusion_seconds_per_view is not None else None
    mean = timings.mean_view_seconds
    if mean is None:
        return None
    remaining = max(row.views_total - row.views_done, 0)
    running_for = min(max((now - row.updated_at).total_seconds(), 0.0), mean) if remaining else 0.0
    return round(remaining * mean - running_for + tail, 1)


def worker_notice(services: Services) -> str | None:
    """ "no worker has been seen for N s" when no worker said it was alive within the stale time."""
    seen = services.queue.worker_seen_seconds_ago()
    if seen is None:
        return f"no worker has been seen on the {services.queue.kind} queue; start one (nr2 worker)"
    if seen > services.settings.stale_after_seconds:
        return f"no worker has been seen for {seen:.0f} s; start one (nr2 worker)"
    return None


def _with_notice(job: Job, notice: str | None) -> Job:
    return job.model_copy(update={"notice": notice}) if job.status == JobStatus.queued and notice else job


def get_job(services: Services, owner: str, job_id: str) -> Job:
    row = services.store.get(job_id, owner)
    job = job_view(row, services.store.fusion_seconds_per_view())
    return _with_notice(job, worker_notice(services)) if job.status == JobStatus.queued else job


def list_jobs(services: Services, owner: str, status: JobStatus | None, limit: int, offset: int) -> JobPage:
    rows, total = services.store.list(owner, status, limit, offset)
    per_view = services.store.fusion_seconds_per_view()
    items = [job_view(r, per_view) for r in rows]
    if any(j.status == JobStatus.queued for j in items):
        notice = worker_notice(services)
        items = [_with_notice(j, notice) for j in items]
    return JobPage(items=items, total=total, limit=limit, offset=offset)


# --------------------------------------------------------------------------- creation


def parse_params(raw: dict[str, object]) -> JobParams:
    """Validated job parameters.

    Raises:
        InvalidRequest: with one entry per invalid field (``loc`` starts with ``params``).
    """
    try:
        return JobParams.model_validate(raw)
    except ValidationError as exc:
        errors = [
            {"loc": ["params", *exc_loc["loc"]], "msg": exc_loc["msg"], "type": exc_loc["type"]}
            for exc_loc in exc.errors(include_url=False)
        ]
        detail = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in errors)
        raise InvalidRequest(f"invalid job parameters: {detail}", errors=errors) from None


def check_idempotency_key(key: str | None) -> str | None:
    if key is None:
        return None
    if not key or len(key) > MAX_IDEMPOTENCY_KEY or not key.isprintable():
        raise InvalidRequest(
            f"Idempotency-Key must be 1 to {MAX_IDEMPOTENCY_KEY} printable characters, got {len(key)} characters"
        )
    return key


def _fingerprint(params: JobParams, archive_sha256: str | None) -> str:
    canonical = json.dumps(params.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(f"{canonical}\n{archive_sha256 or '-'}".encode()).hexdigest()


def _incoming(services: Services, name: str) -> Path:
    path = services.settings.resolved_work_dir / "incoming" / name
    path.mkdir(parents=True, exist_ok=True)
    return path


def create_upload_job(
    services: Services, owner: str, params: JobParams, idempotency_key: str | None
) -> tuple[Job, bool]:
    """A job in ``uploading``: its files come one by one, then a commit (for large scenes)."""
    job_id = uuid.uuid4().hex
    row, created = services.store.create(
        job_id=job_id,
        owner=owner,
        params=params.model_dump(mode="json"),
        idempotency_key=check_idempotency_key(idempotency_key),
        request_hash=_fingerprint(params, None),
        upload_ttl_seconds=services.settings.upload_ttl_seconds,
    )
    if created:
        log.info("job created for upload", extra={"job_id": row.id})
    return job_view(row), created


async def create_job_from_form(
    services: Services,
    owner: str,
    content_type: str,
    body: AsyncIterator[bytes],
    idempotency_key: str | None,
) -> tuple[Job, bool]:
    """Create a job from a multipart body with a ``scene`` archive (and ``params``): validated,
    stored, committed and queued; a body without ``scene`` creates an ``uploading`` job."""
    key = check_idempotency_key(idempotency_key)
    with services.upload_slots.hold(owner):
        return await _create_job_from_form(services, owner, content_type, body, key)


async def _create_job_from_form(
    services: Services, owner: str, content_type: str, body: AsyncIterator[bytes], key: str | None
) -> tuple[Job, bool]:
    staging = await to_thread.run_sync(_incoming, services, f"form-{uuid.uuid4().hex}")
    try:
        form = await receive_form(
            content_type, body, staging / "archive", max_archive_bytes=services.settings.max_upload_bytes
        )
        params = parse_params(parse_params_json(form.params))
        if form.archive is None:
            return await to_thread.run_sync(create_upload_job, services, owner, params, key)
        fingerprint = _fingerprint(params, form.archive_sha256)
        existing = await to_thread.run_sync(services.store.find_idempotent, owner, key, fingerprint)
        if existing is not None:
            return job_view(existing), False
        job_id = uuid.uuid4().hex
        with job_context(job_id):
            scene_dir = staging / "scene"
            limits = UploadLimits.from_settings(services.settings)
            entries = await to_thread.run_sync(extract_archive, form.archive, scene_dir, limits)
            views_total, input_views = await to_thread.run_sync(
                validate_scene, scene_dir, entries, params, services.settings
            )
            return await to_thread.run_sync(
                partial(_create_queued, services, owner, job_id, params, key, fingerprint, scene_dir, entries),
                views_total,
                input_views,
            )
    finally:
        await to_thread.run_sync(lambda: shutil.rmtree(staging, ignore_errors=True))


def _create_queued(
    services: Services,
    owner: str,
    job_id: str,
    params: JobParams,
    key: str | None,
    fingerprint: str,
    scene_dir: Path,
    entries: list[FileEntry],
    views_total: int,
    input_views: int,
) -> tuple[Job, bool]:
    """Row, input objects, commit, then enqueue, for a validated scene; undone on failure."""
    row, created = services.store.create(
        job_id=job_id,
        owner=owner,
        params=params.model_dump(mode="json"),
        idempotency_key=key,
        request_hash=fingerprint,
        upload_ttl_seconds=services.settings.upload_ttl_seconds,
    )
    if not created:
        return job_view(row), False
    try:
        _store_inputs(services, job_id, scene_dir, entries)
        services.store.add_files(job_id, entries)
        services.store.commit(job_id, owner, views_total=views_total, input_views=input_views)
    except BaseException:
        # The request had no effect: a retry with the same key must be able to succeed.
        purge_job(services, job_id)
        raise
    log.info("job created from an archive of %d files", len(entries))
    enqueue(services, job_id)
    return job_view(services.store.get(job_id)), True


def _store_inputs(services: Services, job_id: str, scene_dir: Path, entries: list[FileEntry]) -> None:
    for entry in entries:
        services.storage.put_file(input_key(job_id, entry.path), scene_dir / entry.path)


def validate_scene(scene_dir: Path, entries: list[FileEntry], params: JobParams, settings: Settings) -> tuple[int, int]:
    """Check every file of the scene, then load it with the engine's loader; returns (views to
    reconstruct, views in the scene).

    A scene of photos only (no ``cams/``, no ``pair.txt``) goes to :func:`validate_photos` after the
    view count and the image headers. Otherwise, in order: the view count, files for views the scene
    lacks, image sizes from their headers (before anything is decoded), ground-truth PFM headers, the
    engine's loader (cameras, pairs, full decode of the images), each camera against its image's size.

    Raises:
        InvalidUpload: more views than allowed.
        PayloadTooLarge: an image or depth map above the pixel limit.
        InvalidScene: what the checks or ``mvs.scene.load_scene`` found, with paths relative to the scene.
    """
    from mvs.errors import MVSError
    from mvs.scene import load_scene

    images = sum(1 for e in entries if e.path.startswith("images/"))
    if images > settings.max_views:
        raise InvalidUpload(f"the scene has {images} images, more than the limit of {settings.max_views} views per job")
    if not any(e.path.startswith("cams/") or e.path == "pair.txt" for e in entries):
        check_image_headers(scene_dir, entries, settings.max_image_pixels)
        return validate_photos(scene_dir, entries, params)
    check_view_files(entries)
    check_image_headers(scene_dir, entries, settings.max_image_pixels)
    check_gt_depths(scene_dir, entries, settings.max_image_pixels)
    try:
        scene = load_scene(scene_dir, views=params.views)
    except MVSError as exc:
        message = str(exc).replace(f"{scene_dir}/", "").replace(str(scene_dir), "the scene")
        raise InvalidScene(message) from None
    check_cameras_fit_images(scene)
    return len(scene.views), images


def validate_photos(scene_dir: Path, entries: list[FileEntry], params: JobParams) -> tuple[int, int]:
    """Check a scene of photos without cameras (the worker runs structure from motion first).

    Raises:
        InvalidRequest: ``views`` given (view ids exist only after structure from motion).
        InvalidScene: files other than photos, fewer than 3 photos, unreadable or badly named photos.
    """
    from mvs.errors import MVSError
    from mvs.sfm.photos import list_photos

    others = sorted(e.path for e in entries if not e.path.startswith("images/"))
    if others:
        raise InvalidScene(
            f"a scene without cameras (no cams/ or pair.txt) may hold only photos in images/; found "
            f"{', '.join(others[:5])}: add the cameras and pair.txt, or remove these files"
        )
    if params.views is not None:
        raise InvalidRequest(
            "params.views cannot be used with photos without cameras: view ids are given after structure from motion"
        )
    try:
        photos = list_photos(scene_dir / "images")
    except MVSError as exc:
        raise InvalidScene(str(exc).replace(f"{scene_dir}/", "").replace(str(scene_dir), "the scene")) from None
    return len(photos), len(photos)


def enqueue(services: Services, job_id: str) -> bool:
    """Hand a committed job to the queue; False when the queue is down (the reconciler retries)."""
    try:
        services.queue.enqueue(job_id)
    except Unavailable as exc:
        log.warning("enqueue failed, the reconciler will retry: %s", exc.detail, extra={"job_id": job_id})
        services.store.log(job_id, "warning", "the queue is unavailable; the job will be handed to it later")
        return False
    services.store.mark_enqueued(job_id)
    return True


# --------------------------------------------------------------------------- files and commit


async def put_file(
    services: Services,
    owner: str,
    job_id: str,
    path: str,
    body: AsyncIterator[bytes],
    expected_sha256: str | None,
) -> tuple[UploadedFile, bool]:
    """Store one input file of an uploading job (idempotent: the same path again replaces it)."""
    clean = check_scene_path(path)
    row = await to_thread.run_sync(services.store.get, job_id, owner)
    if row.status != JobStatus.uploading:
        raise Conflict(f"job {job_id} is {row.status}: files can only be added while it is uploading", job_id=job_id)
    if expected_sha256 is not None and (len(expected_sha256) != 64 or not _is_hex(expected_sha256)):
        raise InvalidRequest(f"X-Content-SHA256 must be 64 hex digits, got {expected_sha256!r}")
    with services.upload_slots.hold(owner):
        return await _put_file(services, owner, job_id, clean, body, expected_sha256)


async def _put_file(
    services: Services, owner: str, job_id: str, clean: str, body: AsyncIterator[bytes], expected_sha256: str | None
) -> tuple[UploadedFile, bool]:
    settings = services.settings
    staging = await to_thread.run_sync(_incoming, services, f"file-{uuid.uuid4().hex}")
    try:
        size, digest = await receive_file(body, staging / "body", clean, settings.max_file_bytes)
        if expected_sha256 is not None and digest != expected_sha256.lower():
            raise InvalidUpload(
                f"{clean}: the received bytes have SHA-256 {digest}, not the {expected_sha256.lower()} "
                "given in X-Content-SHA256 (the upload was damaged; send it again)"
            )
        # The bytes go to a key of their own first; they replace the input only inside the store's
        # transaction that checks the job is still uploading, so a PUT refused because a commit won
        # the race changes nothing.
        pending = pending_key(job_id, uuid.uuid4().hex)
        await to_thread.run_sync(services.storage.put_file, pending, staging / "body")
        try:
            created = await to_thread.run_sync(
                partial(
                    services.store.add_file,
                    job_id,
                    owner,
                    FileEntry(clean, size, digest),
                    max_files=settings.max_files,
                    max_upload_bytes=settings.max_upload_bytes,
                    upload_ttl_seconds=settings.upload_ttl_seconds,
                    place=lambda: services.storage.move(pending, input_key(job_id, clean)),
                )
            )
        finally:
            await to_thread.run_sync(services.storage.delete, pending)
    finally:
        await to_thread.run_sync(lambda: shutil.rmtree(staging, ignore_errors=True))
    return UploadedFile(path=clean, size=size, sha256=digest), created


def _is_hex(text: str) -> bool:
    try:
        int(text, 16)
    except ValueError:
        return False
    return True


def list_files(services: Services, owner: str, job_id: str) -> list[UploadedFile]:
    services.store.get(job_id, owner)
    return [UploadedFile(path=f.path, size=f.size, sha256=f.sha256) for f in services.store.files(job_id)]


def commit_job(services: Services, owner: str, job_id: str) -> Job:
    """Validate the uploaded scene and queue the job (a job past uploading is returned as is)."""
    row = services.store.get(job_id, owner)
    if row.status != JobStatus.uploading:
        if row.committed_at is None:
            raise Conflict(f"job {job_id} is {row.status} and cannot be committed", job_id=job_id)
        return job_view(row)
    files = services.store.files(job_id)
    if not files:
        raise InvalidUpload(f"job {job_id} has no files; upload the scene first (PUT /jobs/{job_id}/files/...)")
    staging = _incoming(services, f"commit-{uuid.uuid4().hex}")
    try:
        scene_dir = staging / "scene"
        entries = []
        for f in files:
            size, digest = services.storage.download(input_key(job_id, f.path), scene_dir / f.path)
            if digest != f.sha256:
                raise InvalidUpload(f"{f.path}: the stored file does not match its upload record; upload it again")
            entries.append(FileEntry(f.path, size, digest))
        params = JobParams.model_validate(row.params)
        views_total, input_views = validate_scene(scene_dir, entries, params, services.settings)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    row, changed = services.store.commit(
        job_id, owner, views_total=views_total, input_views=input_views, expected_files=entries
    )
    if changed:
        enqueue(services, job_id)
    return job_view(services.store.get(job_id, owner))


# --------------------------------------------------------------------------- cancel, delete


def cancel_job(services: Services, owner: str, job_id: str) -> Job:
    row = services.store.request_cancel(job_id, owner, retention_seconds=services.settings.retention_seconds)
    return job_view(row)


def delete_job(services: Services, owner: str, job_id: str) -> None:
    """Hide the job at once; its files go now, or when its worker has stopped."""
    row = services.store.mark_deleted(job_id, owner)
    if row.status != JobStatus.running:
        purge_job(services, job_id)


def purge_job(services: Services, job_id: str) -> None:
    """Remove a job's objects, then its rows."""
    services.storage.delete_prefix(job_prefix(job_id))
    services.store.purge(job_id)


# --------------------------------------------------------------------------- results


def job_logs(services: Services, owner: str, job_id: str, since: int, limit: int) -> LogPage:
    services.store.get(job_id, owner)
    rows = services.store.logs(job_id, since, limit)
    lines = [LogLine(seq=r.seq, time=r.time, level=r.level, message=r.message) for r in rows]  # type: ignore[arg-type]
    return LogPage(lines=lines, next=(rows[-1].seq + 1) if rows else since)


def job_artifacts(services: Services, owner: str, job_id: str) -> list[Artifact]:
    services.store.get(job_id, owner)
    return [
        Artifact(name=a.name, kind=a.kind, view_id=a.view_id, size=a.size, sha256=a.sha256)  # type: ignore[arg-type]
        for a in services.store.artifacts(job_id)
    ]


def find_artifact(services: Services, owner: str, job_id: str, name: str, what: str) -> ArtifactRow:
    """The stored artifact ``name`` of the owner's job.

    Raises:
        NotFound: unknown job, or a finished job without this result.
        Conflict: the job has not produced it yet.
    """
    row = services.store.get(job_id, owner)
    artifact = services.store.artifact(job_id, name)
    if artifact is not None:
        return artifact
    status = JobStatus(row.status)
    if not status.terminal:
        raise Conflict(
            f"job {job_id} is {status} (stage {row.stage}, {row.views_done} of {row.views_total} views): "
            f"its {what} is not ready yet",
            job_id=job_id,
        )
    if status != JobStatus.succeeded:
        raise NotFound(f"job {job_id} {status} without a {what}", job_id=job_id)
    raise NotFound(f"job {job_id} has no {what}", job_id=job_id)


def view_artifact_name(kind: str, view_id: int) -> str:
    """The stored name of a view's ``depth`` or ``confidence`` map (:mod:`mvs.io.layout`)."""
    names = view_names(view_id)
    return {"depth": names.depth, "confidence": names.confidence}[kind]


def read_artifact(services: Services, artifact: ArtifactRow) -> bytes:
    return services.storage.get_bytes(artifact.key)
