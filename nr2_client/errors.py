"""Errors of the client, one class per thing a user can do something about.

Every message is one line that says what failed and what to try; :class:`ApiError` keeps the
server's problem details (RFC 9457) so the server's own explanation reaches the user verbatim.
"""

from __future__ import annotations

from api_schemas.jobs import Job
from api_schemas.problems import Problem


class ClientError(Exception):
    """Base class of the errors the client raises on purpose."""


class ServerUnreachable(ClientError):
    """No HTTP answer at all: connection refused, unknown host, timeouts (after the retries)."""


class ApiError(ClientError):
    """The server answered with an error status.

    Attributes:
        status: the HTTP status.
        problem: the problem details of the body, when it had them.
        method, url: the request.
    """

    def __init__(self, message: str, *, status: int, problem: Problem | None, method: str, url: str) -> None:
        super().__init__(message)
        self.status = status
        self.problem = problem
        self.method = method
        self.url = url


class AuthError(ApiError):
    """401/403: a missing, unknown or revoked API key."""


class NotFoundError(ApiError):
    """404: no such job (or it expired, or belongs to another key), or no such result."""


class RequestRejected(ApiError):
    """Another 4xx: invalid parameters or scene, a conflict with the job's status, too large."""


class ServerError(ApiError):
    """5xx after the retries: the server or one of its dependencies failed."""


class JobFailed(ClientError):
    """The job ended in ``failed``; the message carries the server's error text."""

    def __init__(self, job: Job) -> None:
        super().__init__(f"job {job.id} failed: {job.error or 'the server gave no reason'}")
        self.job = job


class JobCanceled(ClientError):
    """The job ended in ``canceled``."""

    def __init__(self, job: Job) -> None:
        super().__init__(f"job {job.id} was canceled")
        self.job = job


class WaitTimeout(ClientError):
    """The job did not finish within the time the caller allowed (it keeps running)."""

    def __init__(self, job: Job, seconds: float) -> None:
        super().__init__(
            f"job {job.id} is still {job.status} ({job.stage}, {job.percent:.0f} %) after {seconds:g} s; "
            f"it keeps running: `nr2 wait {job.id}` to continue waiting"
        )
        self.job = job


class DownloadError(ClientError):
    """A downloaded file does not match the checksum the server announced."""


class LimitExceeded(ClientError):
    """The scene is larger than the server accepts (files, bytes or views); nothing was sent."""
