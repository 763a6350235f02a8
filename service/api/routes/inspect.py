"""What the dashboard shows beyond the result downloads: the input files, a decimated point cloud,
the cameras and per-view depth error maps against the ground truth."""

from __future__ import annotations

import json
from pathlib import PurePosixPath
from typing import Annotated, Literal

import numpy as np
from anyio import to_thread
from fastapi import APIRouter, Path, Query, Request, Response

from api_schemas.jobs import DepthFormat
from mvs.io import layout
from mvs.scene import GT_DEPTH_DIR, GT_POINTS_FILE
from service import jobs
from service.api.deps import OwnerDep, ServicesDep
from service.api.downloads import bytes_response, is_cached
from service.api.problems import PROBLEM_RESPONSES
from service.artifacts import array_to_npy, array_to_png16
from service.context import Services
from service.errors import NotFound
from service.inspection import camera_json, decimate_cloud, depth_error_map, pfm_size
from service.storage import input_key

router = APIRouter(prefix="/jobs/{job_id}", tags=["inspect"], responses=PROBLEM_RESPONSES)

ViewId = Annotated[int, Path(ge=0, description="The view id (the number in its file names).")]
BINARY_SCHEMA = {"schema": {"type": "string", "format": "binary"}}
MEDIA = {".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".png": "image/png", ".txt": "text/plain"}


class _Input:
    """One uploaded input file: its storage key and checksum."""

    def __init__(self, key: str, sha256: str, path: str) -> None:
        self.key, self.sha256, self.path = key, sha256, path


def _input(services: Services, owner: str, job_id: str, path: str) -> _Input:
    services.store.get(job_id, owner)
    for f in services.store.files(job_id):
        if f.path == path:
            return _Input(input_key(job_id, f.path), f.sha256, f.path)
    raise NotFound(f"job {job_id} has no input file {path!r}", job_id=job_id)


def _read(services: Services, key: str) -> bytes:
    return services.storage.get_bytes(key)


@router.get(
    "/inputs/{path:path}",
    summary="An input file of the job's scene (e.g. images/00000000.jpg, gt_points.ply)",
    response_class=Response,
    responses={200: {"description": "The file as uploaded.", "content": {"application/octet-stream": BINARY_SCHEMA}}},
)
def input_file(job_id: str, path: str, request: Request, services: ServicesDep, owner: OwnerDep) -> Response:
    found = _input(services, owner, job_id, path)
    etag = f'"{found.sha256}"'
    name = PurePosixPath(path).name
    headers = {"Content-Disposition": f'inline; filename="{name}"', "X-Content-SHA256": found.sha256}
    if is_cached(request, etag):
        return Response(status_code=304, headers=headers | {"ETag": etag})
    data = _read(services, found.key)
    media = MEDIA.get(PurePosixPath(path).suffix.lower(), "application/octet-stream")
    return bytes_response(request, data, media, etag, headers)


@router.get(
    "/cloud",
    summary="The fused (or ground-truth) point cloud reduced to a point budget, for a viewer",
    description="A random subset of at most `max_points` points (the same subset every time), as binary PLY. "
    "`X-Points-Total` is the size of the whole cloud, `X-Points-Kept` of this one. `source=gt` is the "
    "scene's `gt_points.ply` (404 when the scene has none).",
    response_class=Response,
    responses={200: {"description": "Binary PLY.", "content": {"application/octet-stream": BINARY_SCHEMA}}},
)
def cloud(
    job_id: str,
    request: Request,
    services: ServicesDep,
    owner: OwnerDep,
    source: Annotated[Literal["fused", "gt"], Query(description="fused: the job's result; gt: the scene's.")] = "fused",
    max_points: Annotated[int, Query(ge=1, le=5_000_000, description="Point budget.")] = 300_000,
) -> Response:
    if source == "fused":
        row = jobs.find_artifact(services, owner, job_id, layout.POINTS_FILE, "point cloud")
        key, sha = row.key, row.sha256
    else:
        found = _input(services, owner, job_id, GT_POINTS_FILE)
        key, sha = found.key, found.sha256
    etag = f'"{sha}.{max_points}"'
    if is_cached(request, etag):
        return Response(status_code=304, headers={"ETag": etag})
    result = decimate_cloud(_read(services, key), max_points, f"the {source} cloud of job {job_id}")
    headers = {
        "X-Points-Total": str(result.total),
        "X-Points-Kept": str(result.kept),
        "Content-Disposition": f'attachment; filename="{job_id}_{source}_{result.kept}.ply"',
    }
    return bytes_response(request, result.ply, "application/octet-stream", etag, headers)


def _camera_rows(services: Services, owner: str, job_id: str) -> list[tuple[int, str, str, str]]:
    """(view id, camera key, depth key, depth name) of every view with a stored camera and depth map."""
    services.store.get(job_id, owner)
    rows = {a.name: a for a in services.store.artifacts(job_id)}
    out = []
    for art in sorted(rows.values(), key=lambda a: a.name):
        if art.kind != "camera" or art.view_id is None:
            continue
        depth = rows.get(jobs.view_artifact_name("depth", art.view_id))
        if depth is not None:
            out.append((art.view_id, art.key, depth.key, depth.name))
    return out


async def _head(services: Services, key: str, size: int = 64) -> bytes:
    """The first ``size`` bytes of an object (a PFM header), without reading the rest."""
    parts = [chunk async for chunk in services.storage.stream(key, 0, size)]
    return b"".join(parts)


@router.get(
    "/cameras",
    summary="The cameras of the computed views (intrinsics, world-to-camera, image size), for a viewer",
    responses={200: {"description": "A JSON list, one object per view, in view order."}},
)
async def cameras(job_id: str, services: ServicesDep, owner: OwnerDep) -> Response:
    # async: it reads only the head of each depth map, through the storage's async range stream;
    # its other reads go through the threadpool.
    items = []
    for view_id, cam_key, depth_key, depth_name in await to_thread.run_sync(_camera_rows, services, owner, job_id):
        width, height = pfm_size(await _head(services, depth_key), depth_name)
        text = await to_thread.run_sync(_read, services, cam_key)
        items.append(camera_json(text, width, height, view_id))
    return Response(json.dumps({"items": items}), media_type="application/json")


def _error_map(services: Services, owner: str, job_id: str, view_id: int) -> tuple[np.ndarray, str]:
    depth = jobs.find_artifact(services, owner, job_id, jobs.view_artifact_name("depth", view_id), "depth map")
    names = layout.view_names(view_id)  # the scene's cameras and the job's outputs share these names
    cam = jobs.find_artifact(services, owner, job_id, names.cam, "camera")
    stem = f"{view_id:08d}"
    files = {f.path: f for f in services.store.files(job_id)}
    gt = files.get(f"{GT_DEPTH_DIR}/{stem}.pfm")
    if gt is None:
        raise NotFound(f"job {job_id}: the scene has no ground-truth depth of view {view_id}", job_id=job_id)
    images = [f for p, f in files.items() if p.startswith("images/") and PurePosixPath(p).stem == stem]
    image = images[0] if images else None
    scene_cam = files.get(names.cam)
    if image is None or scene_cam is None:
        raise NotFound(f"job {job_id}: view {view_id} is not in the input scene", job_id=job_id)

    def get(path: str) -> bytes:
        return services.storage.get_bytes(input_key(job_id, path))

    error = depth_error_map(
        services.storage.get_bytes(depth.key),
        services.storage.get_bytes(cam.key),
        get(gt.path),
        get(scene_cam.path),
        get(image.path),
        image.path,
    )
    return error, f"{depth.sha256}.{gt.sha256}"


@router.get(
    "/error/{view_id}",
    summary="Depth error |depth - ground truth| of a view, in scene units (16-bit PNG or npy)",
    description="Only when the scene has `gt_depths/`; the ground truth is resampled to the depth map's pixels "
    "as in `metrics.json`. PNG: `X-Value-Min` / `X-Value-Max` undo the scale, 0 = no value.",
    response_class=Response,
    responses={
        200: {"content": {"image/png": BINARY_SCHEMA, "application/octet-stream": BINARY_SCHEMA}, "description": "Map"}
    },
)
def error_map(
    job_id: str,
    view_id: ViewId,
    request: Request,
    services: ServicesDep,
    owner: OwnerDep,
    format: Annotated[DepthFormat, Query(description="png (16-bit) or npy (float32); pfm is not offered.")] = "png",
) -> Response:
    error, tag = _error_map(services, owner, job_id, view_id)
    etag = f'"{tag}.error.{format}"'
    headers = {"Content-Disposition": f'attachment; filename="{job_id}_error_{view_id:08d}.{format}"'}
    if format == "npy":
        return bytes_response(request, array_to_npy(error), "application/octet-stream", etag, headers)
    png, lo, hi = array_to_png16(error)
    headers |= {"X-Value-Min": repr(lo), "X-Value-Max": repr(hi)}
    return bytes_response(request, png, "image/png", etag, headers)
