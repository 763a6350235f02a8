"""Running one job: claim it, fetch its scene and any views already stored, run the engine view by
view storing each view as soon as it is written, then store the fused results.

:func:`run_job` is safe to call twice for one job, concurrently or after a crash: the store's claim
is the guard (status, owner, heartbeat, attempts), output keys are fixed and every object is
written whole, and a resumed job downloads the views already stored so the engine skips them.
Whatever goes wrong inside the job (a bad scene, out of memory, a bug) ends as a ``failed`` job
with a readable message; only the death of the process itself escapes, and the next claim after
the heartbeat goes stale resumes the job (or fails it after ``max_attempts``).
"""

from __future__ import annotations

import logging
import os
import shutil
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from api_schemas.jobs import JobParams, JobStage, JobStatus
from mvs.io import layout
from service.errors import StorageError
from service.logs import job_context
from service.settings import Settings
from service.storage import ObjectStorage, input_key, output_key
from service.store.jobstore import ArtifactEntry, ClaimOutcome, JobStore, LostClaim
from service.store.tables import JobRow
from worker.engine import Engine
from worker.sfm_stage import SFM_DONE, SFM_PREFIX, SfmReporter, is_photo_scene, sfm_options

if TYPE_CHECKING:
    from mvs.pipeline import ProgressEvent

log = logging.getLogger(__name__)

ENGINE_STAGES = {
    "loading": JobStage.prepare,
    "depth": JobStage.depth,
    "fusion": JobStage.fusion,
    "metrics": JobStage.metrics,
}
"""Stages of ``mvs.pipeline.ProgressEvent`` -> stages of the job."""

TIMED_STAGES = (JobStage.sfm, JobStage.depth, JobStage.fusion, JobStage.metrics)
"""Stages whose duration goes into the job's timings when the next stage starts."""


ARTIFACT_KINDS = {
    layout.DEPTH_DIR: "depth",
    layout.CONFIDENCE_DIR: "confidence",
    layout.CAM_DIR: "camera",
    layout.PREVIEW_DIR: "preview",
    layout.POINTS_FILE: "pointcloud",
    layout.METRICS_FILE: "metrics",
}
"""Top-level entry of the output layout (:mod:`mvs.io.layout`) -> kind of the artifact (``Artifact.kind``)."""


def artifact_kind(name: str) -> str:
    """The kind of an output file from its name in the output layout."""
    return ARTIFACT_KINDS.get(name.split("/", 1)[0], "other")


def default_worker_id() -> str:
    """``host:pid``: distinct for every worker process, also prefork children."""
    return f"{socket.gethostname()}:{os.getpid()}"


@dataclass
class WorkerContext:
    """What a worker process needs, built once per process."""

    settings: Settings
    store: JobStore
    storage: ObjectStorage
    engine: Engine
    worker_id: str = field(default_factory=default_worker_id)

    @property
    def work_dir(self) -> Path:
        return self.settings.resolved_work_dir / "jobs"


def is_out_of_memory(exc: BaseException) -> bool:
    """True for host and GPU out-of-memory errors."""
    if isinstance(exc, MemoryError):
        return True
    torch = sys.modules.get("torch")
    oom = getattr(torch, "OutOfMemoryError", None) if torch is not None else None
    if oom is not None and isinstance(exc, oom):
        return True
    return isinstance(exc, RuntimeError) and "out of memory" in str(exc).lower()


def _free_gpu_memory() -> None:
    torch = sys.modules.get("torch")
    if torch is not None and torch.cuda.is_available():
        torch.cuda.empty_cache()


def run_job(job_id: str, ctx: WorkerContext, stop: threading.Event | None = None) -> ClaimOutcome | JobStatus:
    """Run a job by id if this worker may (see ``JobStore.claim``).

    Args:
        job_id: the job.
        ctx: the worker's store, storage and engine.
        stop: set when the process shuts down; the job then goes back to ``queued`` after its
            current view instead of being canceled.

    Returns:
        The job's status after the run, or why it did not run (``busy``: another worker holds
        it, retry later; ``finished``, ``gone``, ``not_ready``: nothing to do).
    """
    with job_context(job_id):
        claim = ctx.store.claim(
            job_id,
            ctx.worker_id,
            max_attempts=ctx.settings.max_attempts,
            stale_after_seconds=ctx.settings.stale_after_seconds,
        )
        if claim.outcome != ClaimOutcome.claimed:
            log.info("not running job: %s", claim.outcome)
            return claim.outcome
        assert claim.job is not None
        return _JobRun(ctx, claim.job, claim.attempt, stop or threading.Event()).run()


class _Heartbeat(threading.Thread):
    """Refreshes the job's heartbeat; notices when the job is no longer ours."""

    def __init__(self, store: JobStore, job_id: str, worker: str, interval: float) -> None:
        super().__init__(name=f"nr2-heartbeat-{job_id[:8]}", daemon=True)
        self.store, self.job_id, self.worker, self.interval = store, job_id, worker, interval
        self.done = threading.Event()
        self.lost = threading.Event()

    def run(self) -> None:
        with job_context(self.job_id):
            while not self.done.wait(self.interval):
                try:
                    self.store.heartbeat(self.job_id, self.worker)
                except LostClaim:
                    if not self.done.is_set():  # not merely the job's own end racing this beat
                        log.warning("job taken away from this worker; stopping it")
                        self.lost.set()
                    return
                except Exception:  # a database hiccup: try again at the next beat
                    log.exception("heartbeat failed")


class _JobRun:
    def __init__(self, ctx: WorkerContext, job: JobRow, attempt: int, stop: threading.Event) -> None:
        self.ctx = ctx
        self.store = ctx.store
        self.storage = ctx.storage
        self.settings = ctx.settings
        self.job_id = job.id
        self.worker = ctx.worker_id
        self.attempt = attempt
        self.params = JobParams.model_validate(job.params)
        self.stop = stop
        self.root = ctx.work_dir / job.id
        self.scene_dir = self.root / "scene"
        self.out_dir = self.root / "out"
        self.uploaded: set[str] = set()
        self.restored: set[int] = set()
        self.heartbeat = _Heartbeat(ctx.store, job.id, ctx.worker_id, ctx.settings.heartbeat_seconds)
        self._stage: tuple[JobStage, float] | None = None
        self.views_done = 0
        self.views_total = 0

    # ----------------------------------------------------------------- the run

    def run(self) -> JobStatus | ClaimOutcome:
        self.heartbeat.start()
        outcome: JobStatus | ClaimOutcome | None = None
        try:
            outcome = self._run()
            return outcome
        except LostClaim:
            log.warning("the job is no longer run by this worker (deleted, or re-claimed after a stall)")
            outcome = ClaimOutcome.gone
            return outcome
        finally:
            self.heartbeat.done.set()
            self.heartbeat.join(timeout=5)
            if outcome != ClaimOutcome.busy:  # a job handed back may resume here: keep its files
                shutil.rmtree(self.root, ignore_errors=True)

    def _run(self) -> JobStatus | ClaimOutcome:
        from mvs.errors import MVSError
        from mvs.pipeline import Canceled

        started = time.monotonic()
        try:
            self._enter(JobStage.prepare, message="downloading the scene")
            self._download_inputs()
            self._restore_views()
            self._enter(JobStage.prepare, fraction=1.0, prepare_seconds=time.monotonic() - started)
            if is_photo_scene(self.scene_dir):
                self.scene_dir = self._structure_from_motion()
            self.ctx.engine.reconstruct(
                self.scene_dir,
                self.out_dir,
                self.params,
                progress=self._on_progress,
                should_cancel=self._should_cancel,
            )
            self._enter(JobStage.store, message="storing the results")
            store_started = time.monotonic()
            self._store_outputs()
            return self._finish(
                JobStatus.succeeded,
                message=f"succeeded in {time.monotonic() - started:.1f} s",
                store_seconds=time.monotonic() - store_started,
            )
        except Canceled:
            if self.heartbeat.lost.is_set():
                raise LostClaim(self.job_id) from None
            if self.stop.is_set() and not self.store.cancel_requested(self.job_id):
                return self._release("the worker is shutting down")
            return self._finish(JobStatus.canceled, message="canceled")
        except LostClaim:
            raise
        except MVSError as exc:
            return self._fail(f"{type(exc).__name__}: {exc}")
        except StorageError as exc:
            return self._fail(f"object storage error: {exc.detail}")
        except Exception as exc:
            if is_out_of_memory(exc):
                _free_gpu_memory()
                where = f" after {self.views_done} of {self.views_total} views" if self.views_total else ""
                return self._fail(
                    f"out of memory{where} (max_dim={self.params.max_dim}, num_depth={self.params.num_depth}, "
                    f"device {self.settings.device}): retry with a smaller max_dim or num_depth, or on a worker "
                    f"with more memory ({type(exc).__name__}: {str(exc)[:300]})"
                )
            log.exception("job failed with an unexpected error")
            return self._fail(f"internal error ({type(exc).__name__}: {exc}); the worker log has the details")

    def _finish(self, status: JobStatus, message: str, **timings: float | None) -> JobStatus:
        self.heartbeat.done.set()
        self.store.finish(
            self.job_id,
            self.worker,
            status,
            retention_seconds=self.settings.retention_seconds,
            message=message,
            **timings,
        )
        log.info("job %s", status)
        return status

    def _fail(self, error: str) -> JobStatus:
        self.heartbeat.done.set()
        self.store.finish(
            self.job_id, self.worker, JobStatus.failed, retention_seconds=self.settings.retention_seconds, error=error
        )
        log.warning("job failed: %s", error)
        return JobStatus.failed

    def _release(self, reason: str) -> ClaimOutcome:
        self.heartbeat.done.set()
        self.store.release(self.job_id, self.worker, reason)
        log.info("job handed back to the queue: %s", reason)
        return ClaimOutcome.busy

    # ----------------------------------------------------------------- stages and progress

    def _enter(
        self, stage: JobStage, fraction: float = 0.0, message: str | None = None, **timings: float | None
    ) -> None:
        """Report the stage; entering a new one records how long the previous engine stage took."""
        now = time.monotonic()
        if self._stage is None or self._stage[0] != stage:
            if self._stage is not None and self._stage[0] in TIMED_STAGES:
                timings[f"{self._stage[0].value}_seconds"] = now - self._stage[1]
            self._stage = (stage, now)
        elif not fraction and not message and not timings:
            return
        self.store.set_stage(self.job_id, self.worker, stage, fraction, message, **timings)

    def _should_cancel(self) -> bool:
        if self.heartbeat.lost.is_set() or self.stop.is_set():
            return True
        return self.store.cancel_requested(self.job_id)

    def _on_progress(self, event: ProgressEvent) -> None:
        """The engine's progress: store a finished view at once, track the stage."""
        stage = ENGINE_STAGES.get(event.stage)
        if stage is None:
            return
        message = event.message or None
        if stage == JobStage.prepare and self._stage is not None and self._stage[0] == JobStage.sfm:
            return  # the engine loading the scene SfM just wrote: the job stays in sfm until depth starts
        if stage != JobStage.depth:
            self._enter(stage, message=message)
            return
        self.views_done, self.views_total = event.views_done, event.views_total
        if event.view_id is None:
            self.store.set_views_total(self.job_id, self.worker, event.views_total)
            fraction = event.views_done / event.views_total if event.views_total else 0.0
            self._enter(JobStage.depth, fraction=fraction, message=message)
            return
        self._enter(JobStage.depth)
        if event.view_id not in self.restored:  # a restored view is stored already
            self._store_view(event.view_id, event.view_seconds or 0.0)

    # ----------------------------------------------------------------- structure from motion

    def _structure_from_motion(self) -> Path:
        """Photos without cameras: the scene SfM makes of them (or the one an earlier attempt stored)."""
        from mvs.importers.images import import_images
        from mvs.importers.scene_writer import ImportOptions
        from mvs.sfm.photos import list_photos

        target = self.root / "sfm_scene"
        stored = {a.name: a for a in self.store.artifacts(self.job_id) if a.name.startswith(SFM_PREFIX)}
        if SFM_DONE in stored:
            self._enter(JobStage.sfm, message="structure from motion: restoring the cameras an earlier attempt made")
            for name, art in stored.items():
                _, digest = self.storage.download(art.key, target / name[len(SFM_PREFIX) :])
                if digest != art.sha256:
                    raise StorageError(f"stored {name} is damaged (SHA-256 {digest}, recorded {art.sha256})")
            return target
        photos = self.scene_dir / "images"
        count = len(list_photos(photos))
        self._enter(JobStage.sfm, message=f"structure from motion on {count} photos")

        def publish(status: dict, fraction: float, message: str | None) -> None:
            self.store.set_sfm(self.job_id, self.worker, status, fraction, message)

        reporter = SfmReporter(count, publish, self._should_cancel)
        _, result = import_images(
            photos,
            target,
            ImportOptions(overwrite=True),
            sfm_options(self.params, self.ctx.engine.threads),
            progress=reporter,
            work_dir=self.root / "sfm_work",
        )
        status = reporter.finish(result)
        publish(
            status.model_dump(mode="json"),
            1.0,
            f"structure from motion: {len(result.registered)} of {count} photos registered, {result.points} points",
        )
        for warning in result.warnings:
            self.store.log(self.job_id, "warning", warning)
        self._store_sfm_scene(target)
        return target

    def _store_sfm_scene(self, scene: Path) -> None:
        """Store the SfM scene under ``sfm/``, its ``sfm.json`` last (the mark of a complete copy)."""
        files = sorted((p for p in scene.rglob("*") if p.is_file()), key=lambda p: (p.name == "sfm.json", str(p)))
        entries = []
        for path in files:
            name = SFM_PREFIX + path.relative_to(scene).as_posix()
            key = output_key(self.job_id, name)
            size, digest = self.storage.put_file(key, path)
            entries.append(ArtifactEntry(name=name, kind="other", key=key, size=size, sha256=digest))
        self.store.add_artifacts(self.job_id, self.worker, entries, self.attempt)

    # ----------------------------------------------------------------- storage

    def _download_inputs(self) -> None:
        for entry in self.store.files(self.job_id):
            target = self.scene_dir / entry.path
            if target.is_file() and target.stat().st_size == entry.size:
                continue
            size, digest = self.storage.download(input_key(self.job_id, entry.path), target)
            if digest != entry.sha256:
                raise StorageError(
                    f"input file {entry.path} changed in the storage (SHA-256 {digest}, recorded {entry.sha256})"
                )

    def _restore_views(self) -> None:
        """Download the views stored by earlier attempts so the engine skips them."""
        stored = {row.view_id for row in self.store.views(self.job_id)}
        if not stored:
            return
        artifacts = {a.name: a for a in self.store.artifacts(self.job_id)}
        for view_id in sorted(stored):
            names = layout.view_names(view_id)
            if not all(n in artifacts for n in names):
                continue
            for name in names:
                art = artifacts[name]
                target = self.out_dir / name
                _, digest = self.storage.download(art.key, target)
                if digest != art.sha256:
                    target.unlink(missing_ok=True)
                    raise StorageError(f"stored {name} is damaged (SHA-256 {digest}, recorded {art.sha256})")
                self.uploaded.add(name)
            for name, art in artifacts.items():
                if art.view_id == view_id and art.kind == "preview":
                    self.uploaded.add(name)
            self.restored.add(view_id)
        self.store.log(
            self.job_id,
            "info",
            f"attempt {self.attempt}: restored {len(self.restored)} view(s) stored earlier, not recomputed: "
            f"{', '.join(str(v) for v in sorted(self.restored))}",
        )

    def _put(self, name: str, view_id: int | None = None) -> ArtifactEntry:
        key = output_key(self.job_id, name)
        size, digest = self.storage.put_file(key, self.out_dir / name)
        self.uploaded.add(name)
        return ArtifactEntry(name=name, kind=artifact_kind(name), key=key, size=size, sha256=digest, view_id=view_id)

    def _store_view(self, view_id: int, seconds: float) -> None:
        entries = [self._put(name, view_id) for name in layout.view_names(view_id)]
        for name in sorted(layout.preview_names(view_id)):
            if (self.out_dir / name).is_file():
                entries.append(self._put(name, view_id))
        self.store.record_view(
            self.job_id,
            self.worker,
            view_id=view_id,
            seconds=seconds,
            attempt=self.attempt,
            artifacts=entries,
            message=f"view {view_id} computed in {seconds:.2f} s and stored (attempt {self.attempt})",
        )

    def _store_outputs(self) -> None:
        """Store every output file not stored yet (fused cloud, metrics, remaining previews)."""
        entries = []
        for path in sorted(p for p in self.out_dir.rglob("*") if p.is_file()):
            name = path.relative_to(self.out_dir).as_posix()
            if name in self.uploaded or name.endswith((".tmp", ".part")):
                continue
            entries.append(self._put(name, _view_of(name)))
        if entries:
            self.store.add_artifacts(self.job_id, self.worker, entries, self.attempt)


def _view_of(name: str) -> int | None:
    stem = name.rsplit("/", 1)[-1][:8]
    return int(stem) if "/" in name and stem.isdigit() else None


def make_runner(ctx_factory: Callable[[], WorkerContext]) -> Callable[[str, threading.Event], object]:
    """A queue runner (``worker.inprocess.Runner``) over a lazily built worker context."""

    def runner(job_id: str, stop: threading.Event) -> object:
        return run_job(job_id, ctx_factory(), stop)

    return runner
