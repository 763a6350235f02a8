"""Responses for results: a redirect to a presigned URL on S3, else a stream from the storage, and
bytes made on request (a depth map converted to NPY or PNG). Every body that is not a redirect
answers ``Range`` (206 / 416), carries an ``ETag`` and answers ``If-None-Match`` with 304."""

from __future__ import annotations

from fastapi import Request, Response
from fastapi.responses import RedirectResponse, StreamingResponse

from service.artifacts import ByteRange, parse_range
from service.context import Services
from service.store.tables import ArtifactRow


def is_cached(request: Request, etag: str) -> bool:
    """True when ``If-None-Match`` names ``etag`` (or is ``*``)."""
    tags = [t.strip() for t in request.headers.get("if-none-match", "").split(",")]
    return etag in tags or "*" in tags


def _wanted_range(request: Request, etag: str, size: int) -> ByteRange | None:
    """The byte range to send; None for the whole body (no Range, or an ``If-Range`` that no
    longer matches: the representation changed, so a partial body would not fit the old one).

    Raises:
        RangeNotSatisfiable: the range lies outside the body.
    """
    if_range = request.headers.get("if-range")
    wanted = request.headers.get("range") if if_range is None or if_range == etag else None
    return parse_range(wanted, size)


def artifact_response(
    request: Request, services: Services, artifact: ArtifactRow, media_type: str, filename: str
) -> Response:
    """A stored artifact: a presigned redirect where the storage can sign, else streamed."""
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
    if is_cached(request, etag):
        return Response(status_code=304, headers=headers)
    size = artifact.size
    byte_range = _wanted_range(request, etag, size)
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


def bytes_response(
    request: Request, data: bytes, media_type: str, etag: str, headers: dict[str, str] | None = None
) -> Response:
    """Bytes made for this request, with the same ``Range`` / ``ETag`` answers as a stored artifact.

    Args:
        data: the whole body.
        etag: a quoted entity tag that changes whenever ``data`` would (e.g. the source's SHA-256
            and the format).
        headers: further headers (Content-Disposition, ...).
    """
    all_headers = {"Accept-Ranges": "bytes", "ETag": etag, **(headers or {})}
    if is_cached(request, etag):
        return Response(status_code=304, headers=all_headers)
    byte_range = _wanted_range(request, etag, len(data))
    if byte_range is None:
        return Response(data, media_type=media_type, headers=all_headers)
    all_headers["Content-Range"] = byte_range.content_range(len(data))
    return Response(
        data[byte_range.start : byte_range.end + 1], status_code=206, media_type=media_type, headers=all_headers
    )
