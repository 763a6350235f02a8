"""The Python client of the nr2 API (httpx), used by the ``nr2`` command line and by scripts.

>>> from nr2_client import ClientConfig, Nr2Client  # doctest: +SKIP
>>> with Nr2Client(ClientConfig.resolve()) as client:  # doctest: +SKIP
...     result = submit_scene(client, "scene/", JobParams(num_depth=128))
...     job = check_outcome(wait_for_job(client, result.job.id))
...     download_results(client, job.id, "out/", parse_what(["pointcloud", "metrics"]))

The request and response models are those of :mod:`api_schemas`, shared with the server.
"""

from nr2_client.client import Nr2Client
from nr2_client.config import ClientConfig
from nr2_client.errors import (
    ApiError,
    AuthError,
    ClientError,
    DownloadError,
    JobCanceled,
    JobFailed,
    LimitExceeded,
    NotFoundError,
    RequestRejected,
    ServerError,
    ServerUnreachable,
    WaitTimeout,
)
from nr2_client.results import download_results, parse_what
from nr2_client.submit import submit_scene
from nr2_client.waiting import check_outcome, wait_for_job

__all__ = [
    "ApiError",
    "AuthError",
    "ClientConfig",
    "ClientError",
    "DownloadError",
    "JobCanceled",
    "JobFailed",
    "LimitExceeded",
    "Nr2Client",
    "NotFoundError",
    "RequestRejected",
    "ServerError",
    "ServerUnreachable",
    "WaitTimeout",
    "check_outcome",
    "download_results",
    "parse_what",
    "submit_scene",
    "wait_for_job",
]
