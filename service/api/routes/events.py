"""Progress as server-sent events, read from the job store (so any API replica can serve them).

Events: ``progress`` (the job, whenever it changed), ``log`` (each new log line) and ``end``
(the job finished or was deleted; the stream closes). Event ids are ``{version}:{next log line}``;
a client reconnecting with ``Last-Event-ID`` continues where it stopped.
"""

from __future__ import annotations

import json
import time
from collections.abc import AsyncIterator
from typing import Annotated

import anyio
from anyio import to_thread
from fastapi import APIRouter, Header
from fastapi.responses import StreamingResponse

from api_schemas.jobs import JobStatus
from service import jobs
from service.api.deps import OwnerDep, ServicesDep
from service.api.problems import PROBLEM_RESPONSES
from service.context import Services
from service.errors import NotFound

router = APIRouter(prefix="/jobs/{job_id}", tags=["events"], responses=PROBLEM_RESPONSES)


def _parse_last_event_id(value: str | None) -> tuple[int, int]:
    if not value:
        return 0, 0
    version, _, log_next = value.partition(":")
    try:
        parsed = int(version), int(log_next or 0)
    except ValueError:
        return 0, 0
    # An id no stream of this server sent (negative, past a 32-bit integer) starts from the beginning.
    return parsed if all(0 <= n < 2**31 for n in parsed) else (0, 0)


def _event(kind: str, data: object, event_id: str | None = None) -> bytes:
    lines = [f"event: {kind}"]
    if event_id is not None:
        lines.append(f"id: {event_id}")
    lines.append(f"data: {json.dumps(data, default=str)}")
    return ("\n".join(lines) + "\n\n").encode()


async def job_events(services: Services, job_id: str, version: int, log_next: int) -> AsyncIterator[bytes]:
    settings = services.settings
    yield f"retry: {int(settings.sse_poll_seconds * 2000)}\n\n".encode()
    last_sent = time.monotonic()
    while True:
        try:
            row = await to_thread.run_sync(services.store.get, job_id)
        except NotFound:
            yield _event("end", {"id": job_id, "status": "deleted"})
            return
        lines = await to_thread.run_sync(services.store.logs, job_id, log_next, 500)
        for line in lines:
            log_next = line.seq + 1
            payload = {"seq": line.seq, "time": line.time.isoformat(), "level": line.level, "message": line.message}
            yield _event("log", payload, f"{version}:{log_next}")
            last_sent = time.monotonic()
        if row.version != version:
            version = row.version
            job = jobs.job_view(row, await to_thread.run_sync(services.store.fusion_seconds_per_view))
            yield _event("progress", job.model_dump(mode="json"), f"{version}:{log_next}")
            last_sent = time.monotonic()
        if JobStatus(row.status).terminal and not lines:
            yield _event("end", {"id": job_id, "status": row.status}, f"{version}:{log_next}")
            return
        if time.monotonic() - last_sent > settings.sse_keepalive_seconds:
            yield b": keep-alive\n\n"
            last_sent = time.monotonic()
        await anyio.sleep(settings.sse_poll_seconds)


@router.get(
    "/events",
    summary="Progress as server-sent events (progress, log, end)",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/event-stream": {}}, "description": "An event stream."}},
)
def events(
    job_id: str,
    services: ServicesDep,
    owner: OwnerDep,
    last_event_id: Annotated[str | None, Header(alias="Last-Event-ID")] = None,
) -> StreamingResponse:
    services.store.get(job_id, owner)
    version, log_next = _parse_last_event_id(last_event_id)
    return StreamingResponse(
        job_events(services, job_id, version, log_next),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )
