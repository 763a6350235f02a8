"""Pure ASGI middleware: request body limits (checked as the bytes arrive) and request latency."""

from __future__ import annotations

import json
import re
import time
from collections.abc import Callable

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from api_schemas.problems import PROBLEM_BASE, PROBLEM_MEDIA_TYPE
from service.errors import PayloadTooLarge
from service.logs import job_context
from service.metrics import ServiceMetrics
from service.settings import Settings

_FILE_UPLOAD = re.compile(r"^/jobs/[^/]+/files/.+")
_JOB_PATH = re.compile(r"^/jobs/([0-9a-f]{32})(/|$)")


def body_limit(settings: Settings, method: str, path: str, content_type: str) -> int:
    """The largest body a request may send: an archive upload, one file, or a small JSON body."""
    if method == "POST" and path.rstrip("/") == "/jobs" and content_type.startswith("multipart/"):
        return settings.max_archive_request_bytes
    if method == "PUT" and _FILE_UPLOAD.match(path):
        return settings.max_file_bytes
    return settings.max_request_bytes


class BodyLimitMiddleware:
    """Refuses a body larger than its limit with 413: at once when Content-Length says so, else as
    soon as the bytes received pass it (the handler's read raises, nothing more is read)."""

    def __init__(self, app: ASGIApp, settings: Callable[[], Settings]) -> None:
        self.app = app
        self.settings = settings

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        content_type = headers.get(b"content-type", b"").decode("latin-1").lower()
        limit = body_limit(self.settings(), scope["method"], scope["path"], content_type)
        declared = headers.get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit:
            await _send_too_large(
                send, scope["path"], f"the request body of {int(declared)} bytes is larger than the limit of {limit}"
            )
            return
        received = 0

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise PayloadTooLarge(f"the request body is larger than the limit of {limit} bytes")
            return message

        await self.app(scope, limited_receive, send)


async def _send_too_large(send: Send, path: str, detail: str) -> None:
    body = json.dumps(
        {
            "type": PROBLEM_BASE + PayloadTooLarge.slug,
            "title": PayloadTooLarge.title,
            "status": 413,
            "detail": detail,
            "instance": path,
        }
    ).encode()
    await send(
        {
            "type": "http.response.start",
            "status": 413,
            "headers": [
                (b"content-type", PROBLEM_MEDIA_TYPE.encode()),
                (b"content-length", str(len(body)).encode()),
                (b"connection", b"close"),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


class MetricsMiddleware:
    """Observes each request's latency under its route template (``/jobs/{job_id}``, not the id)."""

    def __init__(self, app: ASGIApp, metrics: Callable[[], ServiceMetrics | None]) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        status = {"code": 500}
        started = time.perf_counter()

        async def record_send(message: Message) -> None:
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, record_send)
        finally:
            metrics = self.metrics()
            if metrics is not None:
                route = scope.get("route")
                template = getattr(route, "path", None) or "unmatched"
                metrics.http_seconds.labels(scope["method"], template, str(status["code"])).observe(
                    time.perf_counter() - started
                )


class JobContextMiddleware:
    """Tags the log records of a request about one job (``/jobs/{job_id}...``) with its id."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        match = _JOB_PATH.match(scope.get("path", "")) if scope["type"] == "http" else None
        if match is None:
            await self.app(scope, receive, send)
            return
        with job_context(match.group(1)):
            await self.app(scope, receive, send)
