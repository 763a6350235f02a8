"""Waiting for a job: poll its state and its new log lines until it ends.

Polling survives a restarting server: failures to reach it are retried for ``patience_seconds``
before the wait gives up (the job itself lives on in the server's database).
"""

from __future__ import annotations

import time
from collections.abc import Callable

from api_schemas.jobs import Job, JobStatus, LogLine
from nr2_client.client import Nr2Client
from nr2_client.errors import JobCanceled, JobFailed, ServerError, ServerUnreachable, WaitTimeout

Update = Callable[[Job, list[LogLine]], None]
"""Told the job after every poll, with the log lines that appeared since the last one."""


def wait_for_job(
    client: Nr2Client,
    job_id: str,
    *,
    poll_seconds: float = 1.0,
    timeout_seconds: float | None = None,
    patience_seconds: float = 300.0,
    follow_log: bool = True,
    on_update: Update | None = None,
    on_trouble: Callable[[str], None] | None = None,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> Job:
    """Poll until the job succeeds, fails or is canceled; return its last state.

    Args:
        poll_seconds: pause between polls.
        timeout_seconds: give up after this long (None: wait as long as it takes).
        patience_seconds: how long the server may stay unreachable or failing before the wait gives up.
        follow_log: also fetch the job's new log lines.
        on_update: told the job and its new log lines after each poll.
        on_trouble: told when a poll failed and will be repeated.

    Raises:
        WaitTimeout: ``timeout_seconds`` passed (the job keeps running).
        ServerUnreachable, ServerError: the server stayed away longer than ``patience_seconds``.
        ApiError: the server refused (e.g. an unknown job).
    """
    started = clock()
    trouble_since: float | None = None
    log_next = 0
    job: Job | None = None
    while True:
        try:
            job = client.get_job(job_id)
            lines: list[LogLine] = []
            if follow_log:
                page = client.log(job_id, since=log_next)
                lines, log_next = page.lines, page.next
            trouble_since = None
        except (ServerUnreachable, ServerError) as exc:
            now = clock()
            trouble_since = now if trouble_since is None else trouble_since
            if now - trouble_since > patience_seconds:
                raise
            if on_trouble is not None:
                on_trouble(f"{exc}; still waiting for job {job_id}")
            sleep(poll_seconds)
            continue
        if on_update is not None:
            on_update(job, lines)
        if job.status.terminal:
            return job
        if timeout_seconds is not None and clock() - started >= timeout_seconds:
            raise WaitTimeout(job, timeout_seconds)
        sleep(poll_seconds)


def check_outcome(job: Job) -> Job:
    """The job if it succeeded (or is still going).

    Raises:
        JobFailed: it failed (the message carries the server's error text).
        JobCanceled: it was canceled.
    """
    if job.status == JobStatus.failed:
        raise JobFailed(job)
    if job.status == JobStatus.canceled:
        raise JobCanceled(job)
    return job
