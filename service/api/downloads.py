"""Responses for stored artifacts: a redirect to a presigned URL on S3, else a stream from the
storage with ``Range`` (206 / 416), ``ETag`` (the SHA-256) and ``If-None-Match`` (304)."""

from __future__ import annotations

from fastapi import Request, Response
from fastapi.responses import RedirectResponse, StreamingResponse

from service.artifacts import parse_range
from service.context import Services
from service.store.tables import ArtifactRow


def artifact_response(
    request: Request, services: Services, artifact: ArtifactRow, media_type: str, filename: str
) -> Response:
    settings = services.settings
    if settings.presign_downloads and services.storage.can_presign:
        url = services.storage.presign(artifact.key, settings.presign_expiry_seconds)
        if url is not None:
            return RedirectResponse(url, status_code=307, headers={"X-Content-SHA256": artifact.sha256})
    etag = f'"{artifact.sha256}"'
    headers = {
        "Accept-Ranges": "bytes",
        "ETag": etag,
        "X-Content-SHA256": artifact.sha256,
        "Content-Disposition": f'attachment; filename="{filename}"',
    }
    if etag in [t.strip() for t in request.headers.get("if-none-match", "").split(",")]:
        return Response(status_code=304, headers=headers)
    size = artifact.size
    if_range = request.headers.get("if-range")
    wanted = request.headers.get("range") if if_range is None or if_range == etag else None
    byte_range = parse_range(wanted, size)
    if byte_range is None:
        headers["Content-Length"] = str(size)
        return StreamingResponse(services.storage.stream(artifact.key, 0, size), media_type=media_type, headers=headers)
    headers["Content-Range"] = byte_range.content_range(size)
    headers["Content-Length"] = str(byte_range.length)
    return StreamingResponse(
        services.storage.stream(artifact.key, byte_range.start, byte_range.end + 1),
        status_code=206,
        media_type=media_type,
        headers=headers,
    )
