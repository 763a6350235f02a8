"""The one place that turns errors into HTTP responses: problem details (RFC 9457) with the real
status code and a detail naming what is wrong."""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from api_schemas.problems import PROBLEM_BASE, PROBLEM_MEDIA_TYPE, Problem
from mvs.errors import CameraError, CheckpointError, ConfigError, MVSError, SceneError
from service.errors import RangeNotSatisfiable, ServiceError, Unauthorized
from service.redaction import public_text

log = logging.getLogger(__name__)

ENGINE_ERRORS: list[tuple[type[MVSError], int, str, str]] = [
    (CameraError, 422, "invalid-scene", "Invalid camera"),
    (SceneError, 422, "invalid-scene", "Invalid scene"),
    (ConfigError, 422, "invalid-request", "Invalid parameters"),
    (CheckpointError, 500, "engine", "Engine checkpoint error"),
    (MVSError, 500, "engine", "Engine error"),
]
"""Engine error type -> (status, problem slug, title); first match wins."""

_HTTP_SLUGS = {404: "not-found", 405: "method-not-allowed", 401: "unauthorized", 413: "too-large"}


class ProblemResponse(JSONResponse):
    media_type = PROBLEM_MEDIA_TYPE


def problem(
    status: int,
    slug: str,
    title: str,
    detail: str,
    request: Request,
    headers: dict[str, str] | None = None,
    **extra: Any,
) -> ProblemResponse:
    body = Problem(type=PROBLEM_BASE + slug, title=title, status=status, detail=detail, instance=request.url.path)
    content = body.model_dump(exclude_none=True) | {k: v for k, v in extra.items() if v is not None}
    return ProblemResponse(content, status_code=status, headers=headers)


PROBLEM_SCHEMA_REF = "#/components/schemas/Problem"


def problem_response(description: str) -> dict[str, Any]:
    """An OpenAPI response whose body is a problem-details document (the only error body sent)."""
    return {"description": description, "content": {PROBLEM_MEDIA_TYPE: {"schema": {"$ref": PROBLEM_SCHEMA_REF}}}}


PROBLEM_RESPONSES: dict[int | str, dict[str, Any]] = {
    code: problem_response(text)
    for code, text in {
        401: "Missing, malformed, unknown or revoked API key.",
        404: "No such job for this key (another key's job reads as not found).",
        409: "The request does not fit the job's status.",
        413: "Content too large.",
        422: "Invalid parameters, upload or scene.",
        502: "The object storage failed or holds something unexpected.",
        503: "A dependency is unavailable.",
    }.items()
}
"""Error responses every job route documents in the OpenAPI schema."""

INTERNAL_ERROR = problem_response("An unexpected error; the server log has the details.")
"""The 500 answer, documented on every route (``service.api.app`` adds it)."""


def install_problem_handlers(app: FastAPI) -> None:
    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError) -> ProblemResponse:
        headers = None
        if isinstance(exc, Unauthorized):
            headers = {"WWW-Authenticate": 'ApiKey header="X-API-Key"'}
        if isinstance(exc, RangeNotSatisfiable) and "size" in exc.extra:
            headers = {"Content-Range": f"bytes */{exc.extra['size']}"}
        if "retry_after" in exc.extra:
            headers = {"Retry-After": str(exc.extra["retry_after"])}
        if exc.status in (400, 408):  # the body was not read to its end: the connection cannot be reused
            headers = {"Connection": "close"}
        extra = {k: v for k, v in exc.extra.items() if k not in ("size", "retry_after")}
        # Service errors name what the client sent (its file names, even absolute ones it tried);
        # engine errors below may name server files and are redacted.
        return problem(exc.status, exc.slug, exc.title, exc.detail, request, headers, **extra)

    @app.exception_handler(MVSError)
    async def _engine_error(request: Request, exc: MVSError) -> ProblemResponse:
        for kind, status, slug, title in ENGINE_ERRORS:
            if isinstance(exc, kind):
                if status >= 500:
                    log.error("engine error in a request: %s", exc)
                return problem(status, slug, title, public_text(str(exc)), request)
        raise exc  # unreachable: MVSError is the last entry

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> ProblemResponse:
        errors = [
            {
                "loc": [str(p) if not isinstance(p, int) else p for p in e.get("loc", ())],
                "msg": e.get("msg", ""),
                "type": e.get("type"),
            }
            for e in exc.errors()
        ]
        detail = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in errors)
        return problem(422, "invalid-request", "Invalid request", detail, request, errors=errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> ProblemResponse:
        detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        if exc.status_code == 404 and detail == "Not Found":
            detail = f"no route {request.method} {request.url.path}"
        slug = _HTTP_SLUGS.get(exc.status_code, "http-error")
        return problem(
            exc.status_code,
            slug,
            detail if len(detail) < 60 else "HTTP error",
            detail,
            request,
            dict(exc.headers or {}) or None,
        )

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> ProblemResponse:
        log.exception("unexpected error in %s %s", request.method, request.url.path)
        return problem(
            500, "internal", "Internal error", f"an unexpected {type(exc).__name__}; see the server log", request
        )
