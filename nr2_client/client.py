"""The HTTP client of the nr2 API: one method per endpoint, retries with backoff, errors by kind.

Responses are parsed into the shared models of :mod:`api_schemas`, so the client and the server
cannot disagree about a field. Error responses (problem details, RFC 9457) become
:class:`~nr2_client.errors.ApiError` subclasses carrying the server's ``detail``.

The API key goes in ``X-API-Key`` on requests to the API only: a download redirected to a
presigned object-storage URL is fetched without it.
"""

from __future__ import annotations

import hashlib
import os
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import httpx
from pydantic import BaseModel, ValidationError

from api_schemas.health import Health
from api_schemas.jobs import (
    Artifact,
    ArtifactList,
    Job,
    JobCreate,
    JobOptions,
    JobPage,
    JobParams,
    JobStatus,
    LogPage,
    UploadedFile,
)
from api_schemas.metrics import ReconstructionMetrics
from api_schemas.problems import PROBLEM_MEDIA_TYPE, Problem
from nr2_client.config import API_KEY_ENV, SERVER_ENV, ClientConfig
from nr2_client.errors import (
    ApiError,
    AuthError,
    ClientError,
    DownloadError,
    NotFoundError,
    RequestRejected,
    ServerError,
    ServerUnreachable,
)
from nr2_client.retry import gives_up

CHUNK = 256 * 1024
USER_AGENT = "nr2-client"

RetryNotice = Callable[[str, float], None]
"""Told ``(what failed, seconds until the next try)`` before each retry."""
ByteCounter = Callable[[int], None]
"""Told every number of bytes moved; negative when a retried transfer starts over."""


def sha256_of(path: Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1024 * 1024):
            digest.update(chunk)
    return digest.hexdigest()


def _problem_of(response: httpx.Response) -> Problem | None:
    if not response.headers.get("content-type", "").startswith((PROBLEM_MEDIA_TYPE, "application/json")):
        return None
    try:
        return Problem.model_validate_json(response.content)
    except ValidationError:
        return None


def _error_for(response: httpx.Response, config: ClientConfig) -> ApiError:
    """The error for an error response, with the server's explanation and what to do."""
    problem = _problem_of(response)
    status = response.status_code
    method, url = response.request.method, str(response.request.url)
    if problem is not None:
        text = f"{problem.title}: {problem.detail}"
        if problem.errors:
            text += " (" + "; ".join(f"{'.'.join(str(p) for p in e.loc)}: {e.msg}" for e in problem.errors) + ")"
    else:
        body = response.text.strip().splitlines()[0][:200] if response.text.strip() else response.reason_phrase
        text = f"{response.reason_phrase}: {body}"
    message = f"{method} {response.request.url.path} -> HTTP {status}: {text}"
    kwargs: dict[str, Any] = {"status": status, "problem": problem, "method": method, "url": url}
    if status in (401, 403):
        hint = (
            f"the key given (--api-key or {API_KEY_ENV}) was refused"
            if config.api_key
            else f"give an API key with --api-key or {API_KEY_ENV}"
        )
        return AuthError(f"{message}; {hint}", **kwargs)
    if status == 404:
        return NotFoundError(message, **kwargs)
    if status >= 500:
        return ServerError(message, **kwargs)
    return RequestRejected(message, **kwargs)


def _file_chunks(path: Path, on_bytes: ByteCounter | None, sent: list[int]) -> Iterator[bytes]:
    """The file's bytes in chunks, counting them (``sent[0]``) for a retry to take back."""
    with open(path, "rb") as f:
        while chunk := f.read(CHUNK):
            sent[0] += len(chunk)
            if on_bytes is not None:
                on_bytes(len(chunk))
            yield chunk


class Nr2Client:
    """A client of one nr2 server.

    Args:
        config: server URL, key, timeouts, retry policy.
        http: an ``httpx.Client`` to use (tests); by default one is made for ``config.server``.
        sleep: how to wait between retries (tests pass a recorder).
        on_retry: told about each retry (the CLI shows it on stderr).

    Use as a context manager, or call :meth:`close`.
    """

    def __init__(
        self,
        config: ClientConfig,
        *,
        http: httpx.Client | None = None,
        sleep: Callable[[float], None] = time.sleep,
        on_retry: RetryNotice | None = None,
    ) -> None:
        self.config = config
        self._own_http = http is None
        self._http = http or httpx.Client(
            base_url=config.server,
            timeout=httpx.Timeout(config.timeout_seconds, connect=config.connect_timeout_seconds),
            headers={"User-Agent": USER_AGENT},
            follow_redirects=False,
        )
        self._sleep = sleep
        self.on_retry = on_retry

    def __enter__(self) -> Nr2Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._own_http:
            self._http.close()

    # ------------------------------------------------------------------ transport

    def _auth(self) -> dict[str, str]:
        return {"X-API-Key": self.config.api_key} if self.config.api_key else {}

    def _unreachable(self, exc: httpx.TransportError, attempts: int) -> ServerUnreachable:
        reason = str(exc) or type(exc).__name__
        return ServerUnreachable(
            f"cannot reach the nr2 server at {self.config.server} ({type(exc).__name__}: {reason}) after "
            f"{attempts} tr{'y' if attempts == 1 else 'ies'}; is it running (`nr2 serve`)? "
            f"Set the address with --server or {SERVER_ENV}"
        )

    def request(
        self,
        method: str,
        path: str,
        *,
        json: Any = None,
        params: dict[str, Any] | None = None,
        headers: dict[str, str] | None = None,
        body: Callable[[], Iterable[bytes]] | None = None,
        on_restart: Callable[[], None] | None = None,
        stream: bool = False,
        api: bool = True,
    ) -> httpx.Response:
        """Send a request, retrying transport errors and the retryable statuses; raise on error.

        Args:
            method, path: the request; ``path`` is relative to the server (or an absolute URL).
            json, params, headers: as in httpx.
            body: makes a fresh request body for each try (an upload restarts from its start).
            on_restart: called before a retry of a request whose body was (partly) sent.
            stream: return the response unread (the caller must close it); redirects are returned.
            api: send the API key (False for presigned storage URLs).

        Returns:
            The response, status < 400 (a 3xx only when ``stream``).

        Raises:
            ServerUnreachable: no answer after every try.
            ApiError: an error status (after every try for the retryable ones).
        """
        policy = self.config.retry
        all_headers = {**(self._auth() if api else {}), **(headers or {})}
        for attempt in range(1, policy.attempts + 1):
            last = attempt == policy.attempts
            try:
                request = self._http.build_request(
                    method,
                    path,
                    json=json,
                    params=params,
                    headers=all_headers,
                    content=body() if body is not None else None,
                )
                response = self._http.send(request, stream=stream)
            except httpx.TransportError as exc:
                if gives_up(policy, attempt, exc):
                    raise self._unreachable(exc, attempt) from exc
                wait = policy.delay(attempt)
                self._notify(f"{type(exc).__name__}: {exc}", wait)
                if on_restart is not None:
                    on_restart()
                self._sleep(wait)
                continue
            if response.status_code < 400:
                return response
            if stream:
                response.read()
                response.close()
            if response.status_code in policy.statuses and not last:
                wait = policy.delay(attempt, response.headers.get("retry-after"))
                self._notify(f"HTTP {response.status_code} from {method} {request.url.path}", wait)
                if on_restart is not None:
                    on_restart()
                self._sleep(wait)
                continue
            raise _error_for(response, self.config)
        raise AssertionError("unreachable: the last attempt returns or raises")

    def _notify(self, what: str, wait: float) -> None:
        if self.on_retry is not None:
            self.on_retry(what, wait)

    def _model(self, model: type[BaseModel], response: httpx.Response) -> Any:
        try:
            return model.model_validate_json(response.content)
        except ValidationError as exc:
            raise ClientError(
                f"{response.request.method} {response.request.url.path}: the server's answer is not a "
                f"{model.__name__} ({exc.error_count()} problems: {exc.errors()[0]['msg']}); "
                "is the server an nr2 of the same version?"
            ) from None

    # ------------------------------------------------------------------ system

    def health(self) -> Health:
        """``GET /healthz``: the server is alive (and its version)."""
        return self._model(Health, self.request("GET", "/healthz"))

    def options(self) -> JobOptions:
        """``GET /options``: parameter defaults, their schema and the upload limits."""
        return self._model(JobOptions, self.request("GET", "/options"))

    # ------------------------------------------------------------------ jobs

    def create_job(self, params: JobParams, idempotency_key: str | None = None) -> Job:
        """``POST /jobs`` (JSON): a job in ``uploading`` that waits for its files.

        A retry with the same ``idempotency_key`` returns the job the first request created.
        """
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
        body = JobCreate(params=params).model_dump(mode="json")
        return self._model(Job, self.request("POST", "/jobs", json=body, headers=headers))

    def upload_file(
        self, job_id: str, scene_path: str, local: Path, sha256: str, on_bytes: ByteCounter | None = None
    ) -> UploadedFile:
        """``PUT /jobs/{id}/files/{path}``: one scene file, streamed, with its checksum.

        Args:
            scene_path: the path inside the scene, e.g. ``images/00000000.jpg``.
            local: the file on this machine.
            sha256: its hex SHA-256 (the server refuses the upload when the bytes differ).
            on_bytes: told the bytes sent (negative when a retry starts the file over).
        """
        sent = [0]

        def restart() -> None:
            if on_bytes is not None and sent[0]:
                on_bytes(-sent[0])
            sent[0] = 0

        size = local.stat().st_size
        response = self.request(
            "PUT",
            f"/jobs/{job_id}/files/{scene_path}",
            headers={
                "Content-Type": "application/octet-stream",
                "Content-Length": str(size),
                "X-Content-SHA256": sha256,
            },
            body=lambda: _file_chunks(local, on_bytes, sent),
            on_restart=restart,
        )
        return self._model(UploadedFile, response)

    def list_files(self, job_id: str) -> list[UploadedFile]:
        """``GET /jobs/{id}/files``: what the server holds of an uploading job."""
        response = self.request("GET", f"/jobs/{job_id}/files")
        try:
            return [UploadedFile.model_validate(item) for item in response.json()]
        except (ValueError, TypeError, ValidationError) as exc:
            raise ClientError(f"GET /jobs/{job_id}/files: unexpected answer ({exc})") from None

    def commit(self, job_id: str) -> Job:
        """``POST /jobs/{id}/commit``: the server validates the uploaded scene and queues the job."""
        return self._model(Job, self.request("POST", f"/jobs/{job_id}/commit"))

    def get_job(self, job_id: str) -> Job:
        """``GET /jobs/{id}``: status, stage, progress, ETA, error."""
        return self._model(Job, self.request("GET", f"/jobs/{job_id}"))

    def list_jobs(self, status: JobStatus | None = None, limit: int = 50, offset: int = 0) -> JobPage:
        """``GET /jobs``: the caller's jobs, newest first."""
        params: dict[str, Any] = {"limit": limit, "offset": offset}
        if status is not None:
            params["status"] = status.value
        return self._model(JobPage, self.request("GET", "/jobs", params=params))

    def cancel(self, job_id: str) -> Job:
        """``POST /jobs/{id}/cancel``: at once when uploading or queued, after the current view when running."""
        return self._model(Job, self.request("POST", f"/jobs/{job_id}/cancel"))

    def log(self, job_id: str, since: int = 0, limit: int = 1000) -> LogPage:
        """``GET /jobs/{id}/log``: log lines from ``since`` on."""
        response = self.request("GET", f"/jobs/{job_id}/log", params={"since": since, "limit": limit})
        return self._model(LogPage, response)

    # ------------------------------------------------------------------ results

    def artifacts(self, job_id: str) -> list[Artifact]:
        """``GET /jobs/{id}/artifacts``: every stored result with its size and SHA-256."""
        return self._model(ArtifactList, self.request("GET", f"/jobs/{job_id}/artifacts")).items

    def metrics(self, job_id: str) -> ReconstructionMetrics:
        """``GET /jobs/{id}/metrics``: what the reconstruction measured."""
        return self._model(ReconstructionMetrics, self.request("GET", f"/jobs/{job_id}/metrics"))

    def download_artifact(
        self, job_id: str, artifact: Artifact, dest: Path, on_bytes: ByteCounter | None = None
    ) -> bool:
        """Download one result to ``dest`` (atomically), resuming a ``dest.part`` left by an interrupted run.

        A connection lost in the middle of the body is retried with the policy's backoff, asking
        only for the missing bytes (``Range``). The file is checked against the artifact's SHA-256;
        one that already matches is not fetched again.

        Returns:
            True when bytes were fetched, False when ``dest`` was already complete.

        Raises:
            DownloadError: the bytes received do not match the checksum, twice.
            ApiError, ServerUnreachable: as :meth:`request`.
        """
        if dest.is_file() and dest.stat().st_size == artifact.size and sha256_of(dest) == artifact.sha256:
            return False
        dest.parent.mkdir(parents=True, exist_ok=True)
        part = dest.with_name(dest.name + ".part")
        reported = [0]

        def set_done(done: int) -> None:
            if on_bytes is not None and done != reported[0]:
                on_bytes(done - reported[0])
            reported[0] = done

        policy = self.config.retry
        for _ in range(2):
            for attempt in range(1, policy.attempts + 1):
                try:
                    self._fetch_into(job_id, artifact, part, set_done)
                    break
                except httpx.TransportError as exc:
                    if gives_up(policy, attempt, exc):
                        raise self._unreachable(exc, attempt) from exc
                    wait = policy.delay(attempt)
                    self._notify(f"download of {artifact.name} interrupted ({type(exc).__name__})", wait)
                    self._sleep(wait)
            if part.stat().st_size == artifact.size and sha256_of(part) == artifact.sha256:
                os.replace(part, dest)
                return True
            part.unlink()
            set_done(0)
        raise DownloadError(
            f"{artifact.name} of job {job_id}: the downloaded bytes do not match the server's SHA-256 "
            f"{artifact.sha256} (twice); the stored result may be damaged"
        )

    def _fetch_into(self, job_id: str, artifact: Artifact, part: Path, set_done: Callable[[int], None]) -> None:
        """Append the missing bytes of ``artifact`` to ``part`` (``Range`` from its current size).

        Raises:
            httpx.TransportError: the connection broke while the body was read (``part`` keeps what came).
        """
        url = f"/jobs/{job_id}/artifacts/{artifact.name}"
        api = True
        for _ in range(3):  # the API, then at most two redirects (presigned storage URLs)
            have = part.stat().st_size if part.exists() else 0
            if have > artifact.size:
                part.unlink()
                have = 0
            set_done(have)
            if have == artifact.size:
                return
            # identity: byte ranges and the checksum refer to the stored bytes, not a compressed form
            headers = {"Accept-Encoding": "identity"}
            if have:
                headers |= {"Range": f"bytes={have}-", "If-Range": f'"{artifact.sha256}"'}
            response = self.request("GET", url, headers=headers, stream=True, api=api)
            try:
                if response.is_redirect:
                    url, api = response.headers["location"], False
                    continue
                if response.status_code != 206:
                    have = 0  # the server sent the whole file
                    set_done(0)
                with open(part, "ab" if have else "wb") as out:
                    for chunk in response.iter_bytes():  # as it arrives: a break keeps all of it
                        out.write(chunk)
                        have += len(chunk)
                        set_done(have)
            finally:
                response.close()
            return
        raise ClientError(f"{artifact.name} of job {job_id}: too many redirects")
