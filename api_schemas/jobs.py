"""Jobs: parameters (validated at creation, then frozen), status, progress, files and logs."""

from __future__ import annotations

from datetime import datetime
from enum import StrEnum
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

# The job parameters are declared once, torch-free, in mvs.params; FUSION_MODES and FusionMode are
# re-exported as the API's names of the engine's one list (metrics.json, the client and the worker use them).
from mvs.params import FUSION_MODES, JOB_PARAMS, ConfidenceRule, FusionMode, Precision, SfmMatcher, SmoothingRule  # noqa: F401


class JobStatus(StrEnum):
    """Where a job is in its life. Transitions (``service.store.transitions.TRANSITIONS``)::

    uploading -> queued -> running -> succeeded | failed | canceled
    uploading -> canceled | failed (abandoned upload)
    queued    -> canceled | failed (attempts exhausted)
    """

    uploading = "uploading"
    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    canceled = "canceled"

    @property
    def terminal(self) -> bool:
        """True for succeeded, failed and canceled: nothing changes after."""
        return self in (JobStatus.succeeded, JobStatus.failed, JobStatus.canceled)


class JobStage(StrEnum):
    """What a job is doing; each stage owns a fixed range of the percent (see ``STAGE_PERCENT``)."""

    upload = "upload"
    queued = "queued"
    prepare = "prepare"
    sfm = "sfm"
    depth = "depth"
    fusion = "fusion"
    metrics = "metrics"
    store = "store"
    done = "done"


STAGE_PERCENT: dict[JobStage, tuple[float, float]] = {
    JobStage.upload: (0.0, 0.0),
    JobStage.queued: (0.0, 0.0),
    JobStage.prepare: (0.0, 2.0),
    JobStage.sfm: (2.0, 20.0),
    JobStage.depth: (2.0, 85.0),
    JobStage.fusion: (85.0, 95.0),
    JobStage.metrics: (95.0, 98.0),
    JobStage.store: (98.0, 100.0),
    JobStage.done: (100.0, 100.0),
}
"""Percent range of each stage: progress is ``lo + (hi - lo) * fraction`` and never goes down.

``sfm`` runs only for a scene of photos without cameras; after it the percent stays at its end until the
depth stage passes it."""


def _field(name: str) -> Any:
    """The pydantic field of a job parameter: default, bounds and description from :data:`JOB_PARAMS`."""
    spec = JOB_PARAMS[name]
    return Field(
        spec.default,
        ge=spec.api_ge,
        le=spec.api_le,
        min_length=spec.min_length,
        max_length=spec.max_length,
        description=spec.doc,
    )


class JobParams(BaseModel):
    """Parameters of one reconstruction, validated when the job is created and frozen after.

    Unknown fields are refused, so a typo is an error rather than a silently ignored option.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    # Defaults, bounds and descriptions: mvs.params (the one definition); the names are checked below.
    num_depth: int = _field("num_depth")
    max_dim: int = _field("max_dim")
    views: list[int] | None = _field("views")
    num_src: int = _field("num_src")
    fusion: FusionMode = _field("fusion")
    fixed_rel_depth: float = _field("fixed_rel_depth")
    fixed_reproj_px: float = _field("fixed_reproj_px")
    fixed_min_views: int = _field("fixed_min_views")
    fixed_prob: float = _field("fixed_prob")
    precision: Precision = _field("precision")
    sfm_max_dim: int = _field("sfm_max_dim")
    sfm_matcher: SfmMatcher = _field("sfm_matcher")
    sfm_refine_principal_point: bool = _field("sfm_refine_principal_point")
    confidence: ConfidenceRule = _field("confidence")
    confidence_radius: int = _field("confidence_radius")
    smoothing: SmoothingRule = _field("smoothing")
    smoothing_lambda: float = _field("smoothing_lambda")
    smoothing_sigma: float = _field("smoothing_sigma")
    smoothing_min_confidence: float = _field("smoothing_min_confidence")
    smoothing_keep_confidence: float = _field("smoothing_keep_confidence")

    @field_validator("views")
    @classmethod
    def _views_unique_non_negative(cls, views: list[int] | None) -> list[int] | None:
        if views is None:
            return None
        negative = [v for v in views if v < 0]
        if negative:
            raise ValueError(f"view ids must be >= 0, got {negative}")
        duplicated = sorted({v for v in views if views.count(v) > 1})
        if duplicated:
            raise ValueError(f"view ids must be unique, got {duplicated} more than once")
        return sorted(views)


if list(JobParams.model_fields) != list(JOB_PARAMS):  # checked by construction, at import
    raise TypeError(f"JobParams has fields {list(JobParams.model_fields)}; mvs.params.JOB_PARAMS {list(JOB_PARAMS)}")


class JobTimings(BaseModel):
    """Measured durations in seconds; null until the stage has run."""

    upload_seconds: float | None = Field(None, description="Creation to commit.")
    queued_seconds: float | None = Field(None, description="Commit to the first start on a worker.")
    prepare_seconds: float | None = None
    sfm_seconds: float | None = Field(None, description="Structure from motion (photos without cameras only).")
    depth_seconds: float | None = Field(None, description="Depth stage of the last attempt.")
    fusion_seconds: float | None = None
    metrics_seconds: float | None = None
    store_seconds: float | None = None
    total_seconds: float | None = Field(None, description="Creation to the end.")
    mean_view_seconds: float | None = Field(None, description="Mean measured time of one view.")


class JobInput(BaseModel):
    """What was uploaded."""

    files: int = 0
    bytes: int = 0
    views: int | None = Field(None, description="Views of the scene, known after commit.")


class SfmStatus(BaseModel):
    """Structure from motion of a job submitted as photos without cameras (stage ``sfm``)."""

    step: Literal["features", "matching", "mapping", "undistortion", "done"]
    photos: int = Field(description="Photos uploaded.")
    features_done: int = Field(0, description="Photos whose SIFT features are extracted.")
    verified_pairs: int | None = Field(None, description="Photo pairs with geometrically verified matches.")
    registered: int = Field(0, description="Photos with a recovered camera so far.")
    points: int | None = Field(None, description="Sparse points of the model used.")
    unregistered: list[str] = Field(default_factory=list, description="Photos left out (no camera).")
    dropped: list[str] = Field(default_factory=list, description="Photos only in smaller, unused models.")
    warnings: list[str] = Field(default_factory=list, description="Photos to add or drop, and why.")


class Job(BaseModel):
    """A job as the API reports it."""

    id: str
    status: JobStatus
    stage: JobStage
    params: JobParams
    views_total: int = Field(0, description="Views to reconstruct (after the views filter).")
    views_done: int = 0
    percent: float = Field(0.0, ge=0.0, le=100.0, description="Never decreases.")
    eta_seconds: float | None = Field(
        None, description="Estimated seconds to the end, from the measured view times; null when unknown."
    )
    error: str | None = Field(None, description="A user-readable reason when the job failed.")
    notice: str | None = Field(None, description="Why a queued job may wait, e.g. 'no worker has been seen for 300 s'.")
    cancel_requested: bool = False
    attempts: int = Field(0, description="Times a worker started the job.")
    input: JobInput = Field(default_factory=JobInput)
    timings: JobTimings = Field(default_factory=JobTimings)
    sfm: SfmStatus | None = Field(None, description="Structure-from-motion progress; null for scenes with cameras.")
    created_at: datetime
    updated_at: datetime
    committed_at: datetime | None = None
    started_at: datetime | None = None
    finished_at: datetime | None = None
    expires_at: datetime | None = Field(None, description="When the job and its files will be deleted.")


class JobPage(BaseModel):
    """One page of the caller's jobs, newest first."""

    items: list[Job]
    total: int = Field(description="Jobs matching the filter.")
    limit: int
    offset: int


class JobCreate(BaseModel):
    """Body of ``POST /jobs`` as JSON: a job whose files are uploaded one by one afterwards."""

    model_config = ConfigDict(extra="forbid")

    params: JobParams = Field(default_factory=JobParams)


class UploadedFile(BaseModel):
    """A file of a job's input scene."""

    path: str = Field(description="Path inside the scene, e.g. images/00000000.jpg.")
    size: int
    sha256: str


class Artifact(BaseModel):
    """A stored result file with its checksum."""

    name: str = Field(description="Name inside the job's results, e.g. depths/00000000.pfm.")
    kind: Literal["depth", "confidence", "camera", "preview", "pointcloud", "metrics", "other"]
    view_id: int | None = None
    size: int
    sha256: str


class ArtifactList(BaseModel):
    items: list[Artifact]


class LogLine(BaseModel):
    seq: int = Field(description="0-based line number within the job's log.")
    time: datetime
    level: Literal["debug", "info", "warning", "error"]
    message: str


class LogPage(BaseModel):
    """Log lines from ``since`` on; pass ``next`` as ``since`` to continue."""

    lines: list[LogLine]
    next: int


DepthFormat = Literal["pfm", "npy", "png"]


class UploadLimits(BaseModel):
    """What one job may upload."""

    max_upload_bytes: int = Field(description="Bytes of the whole scene (also of an archive once extracted).")
    max_file_bytes: int = Field(description="Bytes of one file.")
    max_files: int
    max_views: int


class JobOptions(BaseModel):
    """What a job accepts: the parameter defaults, their JSON schema and the upload limits."""

    defaults: JobParams
    params_schema: dict[str, Any]
    limits: UploadLimits
    queue: Literal["inprocess", "celery", "fake"]
