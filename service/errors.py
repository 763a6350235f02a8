"""Typed errors of the service. Each carries the HTTP status and problem type it maps to; the one
handler in ``service.api.problems`` turns them (and engine errors) into problem details."""

from __future__ import annotations


class ServiceError(Exception):
    """Base class of the errors the service raises on purpose."""

    status = 500
    slug = "internal"
    title = "Internal error"

    def __init__(self, detail: str, **extra: object) -> None:
        super().__init__(detail)
        self.detail = detail
        self.extra = extra


class ServiceConfigError(ServiceError):
    """A setting is invalid (raised at start-up, before serving)."""

    slug = "config"
    title = "Invalid service configuration"


class NotFound(ServiceError):
    status = 404
    slug = "not-found"
    title = "Not found"


class Unauthorized(ServiceError):
    status = 401
    slug = "unauthorized"
    title = "Missing or invalid API key"


class Conflict(ServiceError):
    """The request does not fit the job's current status."""

    status = 409
    slug = "conflict"
    title = "Conflict with the job's status"


class PayloadTooLarge(ServiceError):
    status = 413
    slug = "too-large"
    title = "Content too large"


class InvalidUpload(ServiceError):
    """An archive or file that cannot be a scene: corrupt, unsafe paths, wrong names, too many files."""

    status = 422
    slug = "invalid-upload"
    title = "Invalid upload"


class InvalidScene(ServiceError):
    """The uploaded files do not form a usable scene (the engine's scene validation said why)."""

    status = 422
    slug = "invalid-scene"
    title = "Invalid scene"


class InvalidRequest(ServiceError):
    """Malformed parameters or headers."""

    status = 422
    slug = "invalid-request"
    title = "Invalid request"


class IdempotencyMismatch(ServiceError):
    """An Idempotency-Key reused with a different request."""

    status = 422
    slug = "idempotency-key-reused"
    title = "Idempotency key reused with a different request"


class RangeNotSatisfiable(ServiceError):
    status = 416
    slug = "range-not-satisfiable"
    title = "Range not satisfiable"


class Unavailable(ServiceError):
    status = 503
    slug = "unavailable"
    title = "Service unavailable"


class StorageError(ServiceError):
    """The object storage failed or holds something unexpected."""

    status = 502
    slug = "storage"
    title = "Object storage error"


class TooManyRequests(ServiceError):
    """A key has too many uploads in flight at once."""

    status = 429
    slug = "too-many-requests"
    title = "Too many requests"


class RequestTimeout(ServiceError):
    """The client stopped sending its request body."""

    status = 408
    slug = "request-timeout"
    title = "Request body timeout"


class BadFraming(ServiceError):
    """A request whose length is ambiguous (Content-Length together with Transfer-Encoding)."""

    status = 400
    slug = "bad-framing"
    title = "Ambiguous request framing"
