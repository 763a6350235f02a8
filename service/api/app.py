"""The FastAPI application: ``create_app(settings)`` (or services built by the caller)."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

import mvs
from api_schemas.jobs import JobCreate
from api_schemas.problems import Problem
from service.api.dashboard import mount_dashboard
from service.api.docs_ui import install_docs
from service.api.middleware import BodyLimitMiddleware, JobContextMiddleware, MetricsMiddleware
from service.api.problems import INTERNAL_ERROR, install_problem_handlers
from service.api.routes import events, inspect, jobs, results, system
from service.context import QueueFactory, Services, build_services
from service.metrics import ServiceMetrics
from service.reconcile import Maintenance, reconcile
from service.settings import Settings, get_settings

log = logging.getLogger(__name__)

DESCRIPTION = """Batch multi-view depth estimation with NR2-Net.

Send a calibrated image set in the MVSNet layout (`images/`, `cams/`, `pair.txt`), get depth maps,
confidence maps, a fused point cloud and metrics back. Every error is a problem-details body
(`application/problem+json`) with the real HTTP status.

Authentication: an API key in `X-API-Key` (or `Authorization: Bearer`), once any key exists
(`nr2 keys create`). Without keys the server serves clients on its own machine only.
"""


def create_app(
    settings: Settings | None = None,
    services: Services | None = None,
    maintenance: bool = True,
    executor: QueueFactory | None = None,
) -> FastAPI:
    """The API.

    Args:
        settings: the settings (default: :func:`service.settings.get_settings`, read at start-up).
        services: ready-made services (tests); the app then does not close them.
        maintenance: run the reconcile-and-cleanup thread.
        executor: the in-process executor, for ``NR2_QUEUE=inprocess``
            (``worker.inprocess.inprocess_executor``; ``nr2 serve`` passes it).
    """

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        own = services is None
        active = services or build_services(settings or get_settings(), executor=executor)
        app.state.services = active
        runner = None
        if active.queue.starts_empty:
            # The in-process queue starts empty: give it every queued job (and resume stalled ones).
            reconcile(active, all_queued=True)
        if maintenance:
            runner = Maintenance(active)
            runner.start()
        log.info("nr2 API ready (queue %s, storage %s)", active.queue.kind, active.storage.url.split("?", 1)[0])
        try:
            yield
        finally:
            if runner is not None:
                runner.stop()
            if own:
                active.close()

    app = FastAPI(
        title="nr2",
        version=mvs.__version__,
        description=DESCRIPTION,
        lifespan=lifespan,
        docs_url=None,  # served from the package by install_docs, not from a CDN
        redoc_url=None,
    )
    install_docs(app)
    app.state.metrics = ServiceMetrics(lambda: app.state.services)
    install_problem_handlers(app)
    app.add_middleware(BodyLimitMiddleware, settings=lambda: app.state.services.settings)
    app.add_middleware(JobContextMiddleware)
    app.add_middleware(MetricsMiddleware, metrics=lambda: app.state.metrics)
    for module in (system, jobs, results, events, inspect):
        app.include_router(module.router)
    mount_dashboard(app)  # last: the web dashboard at / (its own paths are / and /assets only)
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    return app


def _openapi(app: FastAPI) -> dict:
    """The generated schema, completed: the models only named in hand-written bodies (``JobCreate``,
    ``Problem``), and the 500 problem answer on every operation (any route can fail unexpectedly)."""
    if app.openapi_schema is None:
        from fastapi.openapi.utils import get_openapi

        schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        for model in (JobCreate, Problem):
            extra = model.model_json_schema(ref_template="#/components/schemas/{model}")
            for name, definition in extra.pop("$defs", {}).items():
                components.setdefault(name, definition)
            components.setdefault(model.__name__, extra)
        for operations in schema.get("paths", {}).values():
            for operation in operations.values():
                operation.setdefault("responses", {}).setdefault("500", INTERNAL_ERROR)
        app.openapi_schema = schema
    return app.openapi_schema
