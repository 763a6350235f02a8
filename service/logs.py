"""Process logs: one JSON object per line, every record carrying the ``job_id`` it belongs to.

``job_context(job_id)`` sets the job for the code it wraps (a request, a task); the filter copies
it onto each record, so no call site has to pass it.
"""

from __future__ import annotations

import contextvars
import json
import logging
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime

_job_id: contextvars.ContextVar[str | None] = contextvars.ContextVar("nr2_job_id", default=None)

_STANDARD = set(logging.LogRecord("", 0, "", 0, "", None, None).__dict__) | {"message", "asctime", "job_id"}


@contextmanager
def job_context(job_id: str | None) -> Iterator[None]:
    """Tag every log record made inside the block with ``job_id``."""
    token = _job_id.set(job_id)
    try:
        yield
    finally:
        _job_id.reset(token)


class JobIdFilter(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        if getattr(record, "job_id", None) is None:
            record.job_id = _job_id.get()
        return True


class JsonFormatter(logging.Formatter):
    """``{"time", "level", "logger", "message", "job_id", ...extra, "exc"}`` on one line."""

    def format(self, record: logging.LogRecord) -> str:
        data: dict[str, object] = {
            "time": datetime.fromtimestamp(record.created, UTC).isoformat(timespec="milliseconds"),
            "level": record.levelname.lower(),
            "logger": record.name,
            "message": record.getMessage(),
            "job_id": getattr(record, "job_id", None),
        }
        for key, value in record.__dict__.items():
            if key not in _STANDARD and not key.startswith("_"):
                data[key] = value
        if record.exc_info:
            data["exc"] = self.formatException(record.exc_info)
        return json.dumps(data, default=str)


def configure_logging(level: str = "INFO", json_lines: bool = True) -> None:
    """Send the ``service``, ``worker``, ``mvs``, ``celery`` and ``uvicorn`` logs to stderr."""
    handler = logging.StreamHandler(sys.stderr)
    handler.addFilter(JobIdFilter())
    plain = logging.Formatter("%(asctime)s %(levelname)s %(name)s [%(job_id)s] %(message)s")
    handler.setFormatter(JsonFormatter() if json_lines else plain)
    root = logging.getLogger()
    for old in list(root.handlers):
        if getattr(old, "_nr2", False):
            root.removeHandler(old)
    handler._nr2 = True  # type: ignore[attr-defined]
    root.addHandler(handler)
    root.setLevel(level.upper())
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access", "celery"):
        logging.getLogger(name).handlers = []
        logging.getLogger(name).propagate = True
    for name in ("alembic", "botocore", "urllib3"):
        logging.getLogger(name).setLevel(max(logging.WARNING, root.level))
