"""Settings of the service and the worker, from ``NR2_*`` environment variables.

Read them through :func:`get_settings` (cached); nothing builds settings at import time, so tests
and commands can set the environment first or pass a :class:`Settings` of their own.
"""

from __future__ import annotations

from enum import StrEnum
from functools import lru_cache
from pathlib import Path
from urllib.parse import urlsplit, urlunsplit

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

MIB = 1024 * 1024
GIB = 1024 * MIB


class QueueKind(StrEnum):
    """Which queue runs the jobs."""

    inprocess = "inprocess"
    """A thread pool in the API process: the embedded single-machine default, no broker."""
    celery = "celery"
    """Celery over Redis: workers on any number of machines (``nr2 worker``)."""


def _default_data_dir() -> Path:
    return Path.home() / ".local" / "share" / "nr2"


class Settings(BaseSettings):
    """Every setting of the service; the environment variable is ``NR2_`` + the name in capitals."""

    model_config = SettingsConfigDict(env_prefix="NR2_", extra="ignore", frozen=True)

    data_dir: Path = Field(default_factory=_default_data_dir, description="Root of the embedded defaults.")
    database_url: str | None = Field(
        None, description="SQLAlchemy URL of the job store; default sqlite:///DATA_DIR/nr2.db (WAL)."
    )
    storage_url: str | None = Field(
        None,
        description="Object storage: file:///path, s3://bucket/prefix or memory:///; default file://DATA_DIR/objects.",
    )
    s3_endpoint: str | None = Field(None, description="Endpoint of an S3-compatible store (MinIO, SeaweedFS).")
    s3_region: str = Field("us-east-1", description="Region of the S3 store.")
    s3_allow_http: bool = Field(False, description="Allow a plain-http S3 endpoint.")
    s3_public_endpoint: str | None = Field(
        None,
        description="Endpoint clients reach the S3 store at, for presigned URLs (when it differs from "
        "s3_endpoint, e.g. http://localhost:9000 for MinIO in compose).",
    )
    work_dir: Path | None = Field(
        None, description="Scratch space for uploads and running jobs; default DATA_DIR/work."
    )

    host: str = Field("127.0.0.1", description="Address the API binds to.")
    port: int = Field(8000, ge=1, le=65535, description="Port the API listens on.")
    log_level: str = Field("INFO", description="Python logging level.")
    log_json: bool = Field(True, description="One JSON object per log line (False: plain text).")
    public_metrics: bool = Field(False, description="Serve /metrics without an API key even when keys exist.")

    queue: QueueKind = Field(QueueKind.inprocess, description="inprocess (embedded) or celery (distributed).")
    broker_url: str = Field("redis://127.0.0.1:6379/0", description="Celery broker (Redis).")
    celery_queue: str = Field("nr2", description="Name of the Celery queue of depth jobs.")
    visibility_timeout_seconds: int = Field(
        48 * 3600, ge=60, description="Redis redelivers an unacknowledged job after this; above the longest job."
    )
    inprocess_workers: int = Field(1, ge=1, le=64, description="Parallel jobs of the in-process executor.")
    worker_max_tasks_per_child: int | None = Field(
        None, ge=1, description="Recycle a Celery worker child after this many jobs."
    )
    worker_max_memory_per_child_kib: int | None = Field(
        None, ge=1024, description="Recycle a Celery worker child above this resident memory (KiB)."
    )

    checkpoint: Path | None = Field(None, description="Network checkpoint; default the shipped one.")
    device: str = Field("auto", description="Worker device: auto, cpu, cuda, cuda:N.")
    torch_threads: int | None = Field(
        None,
        ge=1,
        description="CPU threads per job; default: CPU cores / jobs at once on this machine (in-process "
        "workers, or `nr2 worker --concurrency`). Set it for workers started with `celery -A` directly.",
    )

    max_attempts: int = Field(3, ge=1, le=20, description="Starts of a job before it fails for good.")
    heartbeat_seconds: float = Field(10.0, gt=0, description="Interval of a running job's heartbeat.")
    stale_after_seconds: float = Field(
        45.0, gt=0, description="A running job whose heartbeat is older is taken as abandoned."
    )
    reconcile_seconds: float = Field(
        15.0, gt=0, description="Interval of the re-enqueue loop (API, workers) and cleanup (API)."
    )

    max_upload_bytes: int = Field(4 * GIB, ge=1, description="Total bytes of one job's input scene.")
    max_file_bytes: int = Field(512 * MIB, ge=1, description="Bytes of one input file.")
    max_files: int = Field(10000, ge=1, description="Files in one job's input scene.")
    max_views: int = Field(2000, ge=2, description="Views in one scene.")
    max_compression_ratio: float = Field(
        100.0,
        ge=1.0,
        description="An archive (past 1 MiB) and each member (past 64 KiB) may expand at most this much.",
    )
    max_image_pixels: int = Field(
        40_000_000, ge=1, description="Pixels (width x height, read from the header) of one input image."
    )
    max_uploads_per_key: int = Field(
        4, ge=1, description="Uploads (archive POST, file PUT) one key may have in flight; 429 past it."
    )
    body_timeout_seconds: float = Field(
        30.0, gt=0, description="A request body that sends nothing for this long is refused (408)."
    )
    input_retention_seconds: float = Field(
        300.0, ge=0, description="The input of a canceled or failed job is deleted this long after it ended."
    )
    max_request_bytes: int = Field(MIB, ge=1024, description="Body of requests other than uploads (JSON, forms).")

    retention_seconds: float = Field(7 * 86400.0, gt=0, description="Finished jobs are deleted after this.")
    upload_ttl_seconds: float = Field(
        24 * 3600.0, gt=0, description="An upload with no new file for this long is abandoned and deleted."
    )
    presign_downloads: bool = Field(True, description="Redirect downloads to presigned URLs on S3.")
    presign_expiry_seconds: int = Field(3600, ge=60, le=7 * 86400, description="Lifetime of a presigned URL.")
    sse_poll_seconds: float = Field(0.5, gt=0, description="How often the event stream reads the job store.")
    sse_keepalive_seconds: float = Field(
        15.0, gt=0, description="A comment line keeps an idle event stream open this often."
    )

    auto_migrate: bool = Field(True, description="Upgrade the database schema on start.")

    @model_validator(mode="after")
    def _check_consistency(self) -> Settings:
        if self.max_file_bytes > self.max_upload_bytes:
            raise ValueError(
                f"max_file_bytes ({self.max_file_bytes}) must not exceed max_upload_bytes ({self.max_upload_bytes})"
            )
        if self.stale_after_seconds <= self.heartbeat_seconds:
            raise ValueError(
                f"stale_after_seconds ({self.stale_after_seconds}) must exceed heartbeat_seconds "
                f"({self.heartbeat_seconds}), or live jobs look abandoned"
            )
        return self

    @property
    def resolved_database_url(self) -> str:
        """The job store URL with the embedded default filled in."""
        return self.database_url or f"sqlite:///{self.data_dir / 'nr2.db'}"

    @property
    def resolved_storage_url(self) -> str:
        """The object storage URL with the embedded default filled in."""
        return self.storage_url or (self.data_dir / "objects").resolve().as_uri()

    @property
    def resolved_work_dir(self) -> Path:
        """Scratch space with the embedded default filled in."""
        return self.work_dir or self.data_dir / "work"

    @property
    def max_archive_request_bytes(self) -> int:
        """Body limit of ``POST /jobs`` with an archive: the scene plus room for the form."""
        return self.max_upload_bytes + self.max_request_bytes


def redacted_url(url: str) -> str:
    """``url`` without its password (for messages and open endpoints such as ``/readyz``).

    >>> redacted_url("redis://:s3cret@redis:6379/0"), redacted_url("redis://127.0.0.1:6379/0")
    ('redis://:***@redis:6379/0', 'redis://127.0.0.1:6379/0')
    """
    parts = urlsplit(url)
    if parts.password is None:
        return url
    user = parts.username or ""
    host = parts.netloc.rsplit("@", 1)[1]
    return urlunsplit(parts._replace(netloc=f"{user}:***@{host}"))


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process's settings, read from the environment on first use."""
    return Settings()


def _default_text(name: str) -> str:
    info = Settings.model_fields[name]
    if info.default_factory is not None:
        return "~/.local/share/nr2" if name == "data_dir" else "(computed)"
    value = info.default
    if value is None:
        return "unset"
    if isinstance(value, StrEnum):
        return value.value
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, int) and value >= MIB and value % MIB == 0:
        return f"{value} ({value // GIB} GiB)" if value % GIB == 0 else f"{value} ({value // MIB} MiB)"
    return str(value)


def settings_markdown() -> str:
    """The settings as a Markdown table (``docs/SERVICE.md`` holds a copy; a test compares them)."""
    rows = ["| Variable | Default | Meaning |", "|---|---|---|"]
    for name, info in Settings.model_fields.items():
        description = (info.description or "").replace("|", "\\|")
        rows.append(f"| `NR2_{name.upper()}` | `{_default_text(name)}` | {description} |")
    return "\n".join(rows) + "\n"
