"""Pure ASGI middleware: request body limits (checked as the bytes arrive) and request latency."""

from __future__ import annotations

import json
import re
import time
from collections.abc import Callable

import anyio
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from api_schemas.problems import PROBLEM_BASE, PROBLEM_MEDIA_TYPE
from service.errors import BadFraming, PayloadTooLarge, RequestTimeout, ServiceError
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
    soon as the bytes received pass it (the handler's read raises, nothing more is read).

    Also refuses, with 400, a request that sends both Content-Length and Transfer-Encoding (two
    answers to "where does the body end", the root of request smuggling), and, with 408, a body
    that stops arriving for ``body_timeout_seconds`` (a client that promised 1000 bytes and sent 13
    no longer holds a connection and a handler forever)."""

    def __init__(self, app: ASGIApp, settings: Callable[[], Settings]) -> None:
        self.app = app
        self.settings = settings

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        settings = self.settings()
        if b"content-length" in headers and b"transfer-encoding" in headers:
            await _send_problem(
                send,
                scope["path"],
                BadFraming,
                "the request has both Content-Length and Transfer-Encoding headers; send exactly one of them",
            )
            return
        content_type = headers.get(b"content-type", b"").decode("latin-1").lower()
        limit = body_limit(settings, scope["method"], scope["path"], content_type)
        timeout = settings.body_timeout_seconds
        declared = headers.get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit:
            await _send_too_large(
                send, scope["path"], f"the request body of {int(declared)} bytes is larger than the limit of {limit}"
            )
            return
        received = 0
        complete = False

        async def limited_receive() -> Message:
            nonlocal received, complete
            if complete:  # after the body only a disconnect can come: wait for it as long as it takes
                return await receive()
            try:
                with anyio.fail_after(timeout):
                    message = await receive()
            except TimeoutError:
                raise RequestTimeout(
                    f"no byte of the request body arrived for {timeout:g} s after {received} bytes; "
                    "the request was abandoned (send the whole body without pausing)"
                ) from None
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                complete = not message.get("more_body", False)
                if received > limit:
                    raise PayloadTooLarge(f"the request body is larger than the limit of {limit} bytes")
            return message

        await self.app(scope, limited_receive, send)


async def _send_too_large(send: Send, path: str, detail: str) -> None:
    await _send_problem(send, path, PayloadTooLarge, detail)


async def _send_problem(send: Send, path: str, error: type[ServiceError], detail: str) -> None:
    body = json.dumps(
        {
            "type": PROBLEM_BASE + error.slug,
            "title": error.title,
            "status": error.status,
            "detail": detail,
            "instance": path,
        }
    ).encode()
    await send(
        {
            "type": "http.response.start",
            "status": error.status,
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
