"""Jobs: create (one archive, or files one by one and a commit), read, list, cancel, delete."""

from __future__ import annotations

from typing import Annotated

from anyio import to_thread
from fastapi import APIRouter, Header, Query, Request, Response, status

from api_schemas.jobs import Job, JobCreate, JobPage, JobStatus, UploadedFile
from service import jobs
from service.api.deps import OwnerDep, ServicesDep
from service.api.problems import PROBLEM_RESPONSES
from service.errors import InvalidRequest
from service.uploads import parse_params_json

MAX_OFFSET = 2**31 - 1
"""Offsets and line numbers beyond a 32-bit integer are refused (422) before they reach the database."""

router = APIRouter(prefix="/jobs", tags=["jobs"], responses=PROBLEM_RESPONSES)

IdempotencyKey = Annotated[
    str | None,
    Header(
        alias="Idempotency-Key",
        description="Makes a retried create return the job the first request made (same request only).",
    ),
]

CREATE_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "properties": {
                        "scene": {
                            "type": "string",
                            "format": "binary",
                            "description": "The scene in the MVSNet layout as one zip or tar archive "
                            "(images/, cams/, pair.txt; optionally inside one top-level folder). "
                            "Without it the job waits for its files (PUT /jobs/{id}/files/{path}).",
                        },
                        "params": {
                            "type": "string",
                            "description": 'JobParams as a JSON object, e.g. {"num_depth": 128}.',
                        },
                    },
                }
            },
            "application/json": {"schema": {"$ref": "#/components/schemas/JobCreate"}},
        },
    }
}


@router.post(
    "",
    response_model=Job,
    status_code=status.HTTP_202_ACCEPTED,
    summary="Create a job",
    description="With a `scene` archive (multipart): validated, stored and queued (202). Without one, or "
    "with a JSON body: a job in `uploading` (201) that takes its files one by one, then a commit. "
    "A retry with the same `Idempotency-Key` returns the first job (200).",
    openapi_extra=CREATE_BODY,
    responses={
        200: {"model": Job, "description": "The job an earlier request with this key created."},
        201: {"model": Job, "description": "A job waiting for its files."},
    },
)
async def create_job(
    request: Request, response: Response, services: ServicesDep, owner: OwnerDep, idempotency_key: IdempotencyKey = None
) -> Job:
    content_type = request.headers.get("content-type", "")
    if content_type.startswith("multipart/form-data"):
        job, created = await jobs.create_job_from_form(services, owner, content_type, request.stream(), idempotency_key)
    elif content_type.startswith("application/json") or not content_type:
        raw = (await request.body()).decode("utf-8", "replace")
        body = parse_params_json(raw)  # the same JSON checks as the form's params field
        unknown = sorted(set(body) - set(JobCreate.model_fields))
        if unknown:
            raise InvalidRequest(f'unknown fields {unknown} in the body; expected {{"params": {{...}}}}')
        params = jobs.parse_params(body.get("params") or {})  # type: ignore[arg-type]
        job, created = await to_thread.run_sync(jobs.create_upload_job, services, owner, params, idempotency_key)
    else:
        raise InvalidRequest(
            f"unsupported content type {content_type!r}: send multipart/form-data (scene, params) or JSON"
        )
    if not created:
        response.status_code = status.HTTP_200_OK
    elif job.status == JobStatus.uploading:
        response.status_code = status.HTTP_201_CREATED
    response.headers["Location"] = f"/jobs/{job.id}"
    return job


@router.get("", response_model=JobPage, summary="List the caller's jobs, newest first")
def list_jobs(
    services: ServicesDep,
    owner: OwnerDep,
    status_filter: Annotated[JobStatus | None, Query(alias="status", description="Only jobs in this status.")] = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=MAX_OFFSET, description="Jobs to skip (at most 2**31 - 1).")] = 0,
) -> JobPage:
    return jobs.list_jobs(services, owner, status_filter, limit, offset)


@router.get("/{job_id}", response_model=Job, summary="Status, stage, progress, ETA, timings and expiry")
def get_job(job_id: str, services: ServicesDep, owner: OwnerDep) -> Job:
    return jobs.get_job(services, owner, job_id)


@router.put(
    "/{job_id}/files/{path:path}",
    response_model=UploadedFile,
    status_code=status.HTTP_201_CREATED,
    summary="Upload one file of the scene (idempotent: the same path again replaces it)",
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
        }
    },
    responses={200: {"model": UploadedFile, "description": "Replaced the file at this path."}},
)
async def put_file(
    job_id: str,
    path: str,
    request: Request,
    response: Response,
    services: ServicesDep,
    owner: OwnerDep,
    checksum: Annotated[
        str | None,
        Header(alias="X-Content-SHA256", description="SHA-256 of the body; a mismatch is refused (422)."),
    ] = None,
) -> UploadedFile:
    uploaded, created = await jobs.put_file(services, owner, job_id, path, request.stream(), checksum)
    if not created:
        response.status_code = status.HTTP_200_OK
    return uploaded


@router.get("/{job_id}/files", response_model=list[UploadedFile], summary="The files uploaded so far")
def list_files(job_id: str, services: ServicesDep, owner: OwnerDep) -> list[UploadedFile]:
    return jobs.list_files(services, owner, job_id)


@router.post(
    "/{job_id}/commit",
    response_model=Job,
    status_code=status.HTTP_202_ACCEPTED,
    summary="Validate the uploaded scene and queue the job (idempotent)",
)
def commit_job(job_id: str, services: ServicesDep, owner: OwnerDep) -> Job:
    return jobs.commit_job(services, owner, job_id)


@router.post(
    "/{job_id}/cancel",
    response_model=Job,
    summary="Cancel: at once when uploading or queued; a running job stops after its current view",
)
def cancel_job(job_id: str, services: ServicesDep, owner: OwnerDep) -> Job:
    return jobs.cancel_job(services, owner, job_id)


@router.delete(
    "/{job_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    summary="Delete the job and its files (a running job is stopped first)",
)
def delete_job(job_id: str, services: ServicesDep, owner: OwnerDep) -> Response:
    jobs.delete_job(services, owner, job_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
