"""Downloading a job's results into a folder, with the names they have on the server.

``points.ply``, ``metrics.json``, ``depths/{id:08d}.pfm``, ``confidence/{id:08d}.pfm``,
``cams/...``, ``previews/...``: the layout :func:`mvs.pipeline.reconstruct` writes, so a download
looks like a local run. Files already present with the right checksum are not fetched again,
and an interrupted download continues where it stopped.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

from api_schemas.jobs import Artifact
from mvs.errors import ConfigError
from nr2_client.client import ByteCounter, Nr2Client
from nr2_client.errors import ClientError

WHAT_KINDS: dict[str, frozenset[str]] = {
    "pointcloud": frozenset({"pointcloud"}),
    "depth": frozenset({"depth"}),
    "confidence": frozenset({"confidence"}),
    "cameras": frozenset({"camera"}),
    "previews": frozenset({"preview"}),
    "metrics": frozenset({"metrics"}),
    "other": frozenset({"other"}),
}
"""Names accepted by ``--what`` and the artifact kinds they select; ``all`` selects every kind."""
DEFAULT_WHAT = ("pointcloud", "metrics")


def parse_what(items: Iterable[str]) -> frozenset[str]:
    """The artifact kinds of ``--what`` values (comma-separated lists allowed).

    Raises:
        ConfigError: an unknown name.
    """
    kinds: set[str] = set()
    for item in items:
        for name in (n.strip().lower() for n in item.split(",")):
            if not name:
                continue
            if name == "all":
                kinds |= set().union(*WHAT_KINDS.values())
            elif name in WHAT_KINDS:
                kinds |= WHAT_KINDS[name]
            else:
                raise ConfigError(f"--what: unknown result {name!r}; choose from {', '.join([*WHAT_KINDS, 'all'])}")
    return frozenset(kinds)


def destination(out_dir: Path, name: str) -> Path:
    """Where artifact ``name`` goes under ``out_dir``.

    Raises:
        ClientError: a name that would leave the folder (the server should never send one).
    """
    parts = PurePosixPath(name).parts
    if not parts or name.startswith("/") or ".." in parts or "\\" in name:
        raise ClientError(f"the server listed a result with an unsafe name {name!r}; not written")
    return out_dir.joinpath(*parts)


@dataclass(frozen=True)
class DownloadResult:
    """What a download left in ``out_dir``.

    Attributes:
        files: every selected result, downloaded now or already there.
        fetched: how many were downloaded now.
        pointcloud, metrics: the point cloud and metrics files, when selected and present.
        missing: kinds asked for that the job has no result of.
        everything: True when none of the kinds existed and every result was downloaded instead.
    """

    out_dir: Path
    files: list[Path] = field(default_factory=list)
    fetched: int = 0
    pointcloud: Path | None = None
    metrics: Path | None = None
    missing: list[str] = field(default_factory=list)
    everything: bool = False


def download_results(
    client: Nr2Client,
    job_id: str,
    out_dir: str | Path,
    kinds: frozenset[str],
    *,
    on_plan: Callable[[list[Artifact]], None] | None = None,
    on_bytes: ByteCounter | None = None,
    everything_if_none: bool = False,
) -> DownloadResult:
    """Download the job's results of the given kinds into ``out_dir``.

    Kinds the job has no result of are listed in :attr:`DownloadResult.missing`.

    Args:
        everything_if_none: when the job has none of ``kinds``, download all its results instead
            of failing (for default selections, e.g. a job whose engine did not fuse a cloud).

    Raises:
        ClientError: no result of any of those kinds exists (yet), and ``everything_if_none`` is False.
        DownloadError: a file arrived damaged twice.
        ApiError, ServerUnreachable: as the client's requests.
    """
    out_dir = Path(out_dir)
    artifacts = client.artifacts(job_id)
    chosen = [a for a in artifacts if a.kind in kinds]
    everything = not chosen and everything_if_none
    if everything:
        chosen = list(artifacts)
    if not chosen:
        have = sorted({a.kind for a in artifacts})
        raise ClientError(
            f"job {job_id} has no results of the kinds asked for ({', '.join(sorted(kinds))}); "
            f"it has {', '.join(have) if have else 'none yet'}"
        )
    if on_plan is not None:
        on_plan(chosen)
    files, fetched = [], 0
    pointcloud = metrics = None
    for artifact in chosen:
        dest = destination(out_dir, artifact.name)
        fetched += client.download_artifact(job_id, artifact, dest, on_bytes)
        files.append(dest)
        if artifact.kind == "pointcloud":
            pointcloud = dest
        elif artifact.kind == "metrics":
            metrics = dest
    missing = sorted(kinds - {a.kind for a in artifacts})
    return DownloadResult(out_dir, files, fetched, pointcloud, metrics, missing, everything)
