"""Liveness, readiness (database, storage, broker), Prometheus metrics and the parameter schema."""

from __future__ import annotations

from typing import Annotated
from urllib.parse import urlsplit

from fastapi import APIRouter, Depends, Request, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST

import mvs
from api_schemas.health import Check, Health, Readiness
from api_schemas.jobs import JobOptions, JobParams
from api_schemas.jobs import UploadLimits as UploadLimitsOut
from service import jobs
from service.api.deps import OwnerDep, ServicesDep, get_metrics_owner
from service.api.problems import PROBLEM_RESPONSES
from service.queues import CeleryQueue

router = APIRouter(tags=["system"])


@router.get("/healthz", response_model=Health, summary="The process is alive (no dependency checked)")
def healthz() -> Health:
    return Health(version=mvs.__version__)


@router.get(
    "/readyz",
    response_model=Readiness,
    summary="Database, object storage and broker answer",
    description="`database`: the job store answers a query; `storage`: the object storage answers a "
    "lookup; `broker`: the queue can take jobs (Redis for Celery; the in-process executor is running). "
    "503 with the same body when one of them does not, its `detail` saying why. `workers` says whether "
    "a worker was seen within the stale time ('no worker has been seen for N s'); it does not make the "
    "API unready.",
    responses={503: {"model": Readiness, "description": "A dependency does not answer."}},
)
def readyz(services: ServicesDep) -> Response:
    db_backend = "sqlite" if services.db.is_sqlite else services.db.engine.dialect.name
    queue = services.queue
    broker = f"celery broker {queue.broker_name}" if isinstance(queue, CeleryQueue) else f"{queue.kind} executor"
    checks: dict[str, Check] = {}
    for name, probe, what in (
        ("database", services.db.ping, f"{db_backend} database"),
        ("storage", services.storage.ping, f"{urlsplit(services.storage.url).scheme} object storage"),
        ("broker", queue.ping, broker),
    ):
        try:
            probe()
            checks[name] = Check(ok=True, detail=f"{what} answers")
        except Exception as exc:  # a readiness probe reports any failure, it does not raise
            reason = (str(exc).strip().splitlines() or [""])[0][:500]
            checks[name] = Check(ok=False, detail=f"{what}: {type(exc).__name__}: {reason}")
    ready = all(c.ok for c in checks.values())
    notice = jobs.worker_notice(services)
    workers = Check(ok=notice is None, detail=notice or "a worker was seen within the stale time")
    body = Readiness(status="ready" if ready else "not ready", checks=checks, workers=workers)
    return JSONResponse(body.model_dump(), status_code=200 if ready else 503)


@router.get(
    "/metrics",
    summary="Prometheus metrics (the caller's jobs by status, queue length, view seconds, HTTP latency)",
    response_class=Response,
    responses={
        200: {"content": {CONTENT_TYPE_LATEST: {}}, "description": "Prometheus text format."},
        401: PROBLEM_RESPONSES[401],
    },
)
def metrics(request: Request, owner: Annotated[str | None, Depends(get_metrics_owner)]) -> Response:
    return Response(request.app.state.metrics.render(owner), media_type=CONTENT_TYPE_LATEST)


@router.get(
    "/options",
    response_model=JobOptions,
    summary="Job parameters (defaults, schema) and upload limits",
    responses={401: PROBLEM_RESPONSES[401]},
)
def options(services: ServicesDep, _: OwnerDep) -> JobOptions:
    s = services.settings
    return JobOptions(
        defaults=JobParams(),
        params_schema=JobParams.model_json_schema(),
        limits=UploadLimitsOut(
            max_upload_bytes=s.max_upload_bytes,
            max_file_bytes=s.max_file_bytes,
            max_files=s.max_files,
            max_views=s.max_views,
        ),
        queue=services.queue.kind,
    )
