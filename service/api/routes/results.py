"""Results of a job: point cloud, depth and confidence maps, metrics, artifacts and the log."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Query, Request, Response
from pydantic import ValidationError

from api_schemas.jobs import ArtifactList, DepthFormat, LogPage
from api_schemas.metrics import ReconstructionMetrics
from mvs.io import layout
from service import jobs
from service.api.deps import OwnerDep, ServicesDep
from service.api.downloads import artifact_response, bytes_response, is_cached
from service.api.problems import PROBLEM_RESPONSES, problem_response
from service.artifacts import array_to_npy, array_to_png16, pfm_to_array
from service.errors import StorageError

router = APIRouter(prefix="/jobs/{job_id}", tags=["results"], responses=PROBLEM_RESPONSES)
# Every handler here is a plain ``def``: FastAPI runs it in its threadpool, so the database and
# storage reads and the conversions never block the event loop (docs/ARCHITECTURE.md, "Handlers").

ViewId = Annotated[int, Path(ge=0, le=99_999_999, description="The view id (the number in its file names).")]
Format = Annotated[DepthFormat, Query(description="pfm (as stored), npy (float32 array) or png (16-bit).")]

BINARY_SCHEMA = {"schema": {"type": "string", "format": "binary"}}
BINARY = {"description": "The file.", "content": {"application/octet-stream": BINARY_SCHEMA}}
DOWNLOAD_RESPONSES = {
    200: BINARY,
    206: {
        "description": "The byte range the Range header asked for (Content-Range says which).",
        "content": {"application/octet-stream": BINARY_SCHEMA},
    },
    304: {"description": "Not modified (If-None-Match matched the ETag)."},
    307: {"description": "Redirect to a presigned URL of the object storage (S3)."},
    416: problem_response("The range lies outside the file."),
}


@router.get(
    "/pointcloud",
    summary="The fused point cloud (binary PLY)",
    response_class=Response,
    responses=DOWNLOAD_RESPONSES | {200: BINARY | {"description": "The cloud as binary little-endian PLY."}},
)
def pointcloud(job_id: str, request: Request, services: ServicesDep, owner: OwnerDep) -> Response:
    artifact = jobs.find_artifact(services, owner, job_id, layout.POINTS_FILE, "point cloud")
    return artifact_response(request, services, artifact, "application/octet-stream", f"{job_id}.ply")


def _view_map(
    kind: str, job_id: str, view_id: int, fmt: str, request: Request, services: ServicesDep, owner: str
) -> Response:
    name = jobs.view_artifact_name(kind, view_id)
    artifact = jobs.find_artifact(services, owner, job_id, name, f"{kind} map of view {view_id}")
    stem = f"{job_id}_{kind}_{view_id:08d}"
    if fmt == "pfm":
        return artifact_response(request, services, artifact, "application/octet-stream", f"{stem}.pfm")
    # A conversion is a function of the stored map: its tag is the map's SHA-256 and the format.
    etag = f'"{artifact.sha256}.{fmt}"'
    headers = {"Content-Disposition": f'attachment; filename="{stem}.{fmt}"', "X-Source-SHA256": artifact.sha256}
    if is_cached(request, etag):
        return Response(status_code=304, headers=headers | {"ETag": etag})
    values = pfm_to_array(jobs.read_artifact(services, artifact))
    if fmt == "npy":
        return bytes_response(request, array_to_npy(values), "application/octet-stream", etag, headers)
    png, lo, hi = array_to_png16(values)
    headers |= {"X-Value-Min": repr(lo), "X-Value-Max": repr(hi)}
    return bytes_response(request, png, "image/png", etag, headers)


MAP_RESPONSES = DOWNLOAD_RESPONSES | {
    200: {
        "content": {"application/octet-stream": BINARY_SCHEMA, "image/png": BINARY_SCHEMA},
        "description": "PFM, NPY or 16-bit PNG (X-Value-Min/Max undo the scale)",
    }
}
"""The answers of the per-view map downloads (depth and confidence)."""


@router.get(
    "/depth/{view_id}",
    summary="Depth map of a view (metric depth at the processed resolution)",
    response_class=Response,
    responses=MAP_RESPONSES,
)
def depth(
    job_id: str, view_id: ViewId, request: Request, services: ServicesDep, owner: OwnerDep, format: Format = "pfm"
) -> Response:
    return _view_map("depth", job_id, view_id, format, request, services, owner)


@router.get(
    "/confidence/{view_id}",
    summary="Confidence map of a view (max probability, 0..1)",
    response_class=Response,
    responses=MAP_RESPONSES,
)
def confidence(
    job_id: str, view_id: ViewId, request: Request, services: ServicesDep, owner: OwnerDep, format: Format = "pfm"
) -> Response:
    return _view_map("confidence", job_id, view_id, format, request, services, owner)


@router.get("/metrics", response_model=ReconstructionMetrics, summary="What the reconstruction measured")
def metrics(job_id: str, services: ServicesDep, owner: OwnerDep) -> ReconstructionMetrics:
    artifact = jobs.find_artifact(services, owner, job_id, layout.METRICS_FILE, "metrics")
    data = jobs.read_artifact(services, artifact)
    try:
        return ReconstructionMetrics.model_validate_json(data)
    except ValidationError as exc:
        raise StorageError(f"the stored metrics of job {job_id} do not match the metrics schema: {exc}") from None


@router.get("/artifacts", response_model=ArtifactList, summary="Every stored result with its SHA-256")
def artifacts(job_id: str, services: ServicesDep, owner: OwnerDep) -> ArtifactList:
    return ArtifactList(items=jobs.job_artifacts(services, owner, job_id))


@router.get(
    "/artifacts/{name:path}",
    summary="Download any stored result by name (e.g. previews/00000000_depth.png)",
    response_class=Response,
    responses=DOWNLOAD_RESPONSES
    | {
        200: {
            "description": "The file: PNG previews, JSON metrics, text cameras, binary maps and clouds.",
            "content": {t: BINARY_SCHEMA for t in ("application/octet-stream", "image/png", "application/json")}
            | {"text/plain": {"schema": {"type": "string"}}},
        }
    },
)
def artifact(job_id: str, name: str, request: Request, services: ServicesDep, owner: OwnerDep) -> Response:
    row = jobs.find_artifact(services, owner, job_id, name, f"result {name!r}")
    media = (
        "image/png"
        if name.endswith(".png")
        else "application/json"
        if name.endswith(".json")
        else ("text/plain" if name.endswith(".txt") else "application/octet-stream")
    )
    return artifact_response(request, services, row, media, name.rsplit("/", 1)[-1])


@router.get("/log", response_model=LogPage, summary="Log lines from line `since` on")
def job_log(
    job_id: str,
    services: ServicesDep,
    owner: OwnerDep,
    since: Annotated[
        int, Query(ge=0, le=2**31 - 1, description="First line to return (0-based); pass `next` to continue.")
    ] = 0,
    limit: Annotated[int, Query(ge=1, le=5000)] = 1000,
) -> LogPage:
    return jobs.job_logs(services, owner, job_id, since, limit)
