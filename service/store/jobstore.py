"""The job store: the only code that writes job rows, one class for every caller.

Its methods are grouped by the role that calls them, one module each:

- :mod:`service.store.creation`: the API (create, upload, commit, cancel, delete) and ``nr2 keys adopt``;
- :mod:`service.store.queries`: reads;
- :mod:`service.store.claims`: the worker (claim, heartbeat, progress, finish);
- :mod:`service.store.scans`: the reconciler and the retention sweep;
- :mod:`service.store.metrics`: ``/metrics`` and the ETA;

on the rules of :mod:`service.store.transitions` (the row lock, the allowed status changes and the
typed :class:`IllegalTransition`). Callers import everything from here.
"""

from __future__ import annotations

from service.store.claims import ArtifactEntry, Claim, ClaimOutcome, LostClaim, WorkerClaims
from service.store.creation import FileEntry, JobCreation
from service.store.metrics import JobMetrics
from service.store.queries import JobQueries
from service.store.scans import ReconcilerScans
from service.store.transitions import TRANSITIONS, IllegalTransition, utcnow

__all__ = [
    "TRANSITIONS",
    "ArtifactEntry",
    "Claim",
    "ClaimOutcome",
    "FileEntry",
    "IllegalTransition",
    "JobStore",
    "LostClaim",
    "utcnow",
]


class JobStore(JobCreation, JobQueries, WorkerClaims, ReconcilerScans, JobMetrics):
    """Every read and write of jobs (``JobStore(db)``; the clock is a parameter for tests)."""
