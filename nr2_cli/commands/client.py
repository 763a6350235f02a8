"""The HTTP client commands: ``nr2 submit|status|wait|download|cancel|list``.

Server and key come from ``--server`` / ``--api-key`` or ``NR2_SERVER`` / ``NR2_API_KEY``. Data goes
to stdout (``--json`` for scripts), progress and diagnostics to stderr. Exit codes tell the
failure kinds apart (see :data:`CLIENT_EXIT_CODES`).
"""

from __future__ import annotations

import json
from pathlib import Path

import typer
from pydantic import ValidationError
from rich.markup import escape
from rich.progress import (
    BarColumn,
    DownloadColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
    TransferSpeedColumn,
)

from api_schemas.jobs import Job, JobParams, JobStage, JobStatus, LogLine
from api_schemas.metrics import ReconstructionMetrics
from nr2_cli.errors import register_errors
from nr2_cli.output import emit_json, info, result, stderr
from nr2_client.client import Nr2Client
from nr2_client.config import API_KEY_ENV, SERVER_ENV, ClientConfig
from nr2_client.errors import (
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
from nr2_client.results import DEFAULT_WHAT, DownloadResult, download_results, parse_what
from nr2_client.submit import UploadPlan, submit_scene
from nr2_client.waiting import check_outcome, wait_for_job

EXIT_UNREACHABLE = 30
EXIT_AUTH = 31
EXIT_NOT_FOUND = 32
EXIT_REJECTED = 33
EXIT_SERVER = 34
EXIT_JOB_FAILED = 35
EXIT_JOB_CANCELED = 36
EXIT_WAIT_TIMEOUT = 37
EXIT_DOWNLOAD = 38
EXIT_CLIENT = 39

CLIENT_EXIT_CODES: list[tuple[type[BaseException], int, str]] = [
    (ServerUnreachable, EXIT_UNREACHABLE, "server unreachable"),
    (AuthError, EXIT_AUTH, "not authorized"),
    (NotFoundError, EXIT_NOT_FOUND, "not found"),
    (LimitExceeded, EXIT_REJECTED, "scene too large for the server"),
    (RequestRejected, EXIT_REJECTED, "request rejected"),
    (ServerError, EXIT_SERVER, "server error"),
    (JobFailed, EXIT_JOB_FAILED, "job failed"),
    (JobCanceled, EXIT_JOB_CANCELED, "job canceled"),
    (WaitTimeout, EXIT_WAIT_TIMEOUT, "still running"),
    (DownloadError, EXIT_DOWNLOAD, "damaged download"),
    (ClientError, EXIT_CLIENT, "client error"),
]
"""Failure kind -> exit code (0 success, 2 usage, 3 bad scene as found by the local check)."""
register_errors(CLIENT_EXIT_CODES)

SERVER = typer.Option(None, "--server", envvar=SERVER_ENV, help="API base URL (default http://127.0.0.1:8000).")
API_KEY = typer.Option(None, "--api-key", envvar=API_KEY_ENV, help="API key (sent as X-API-Key).", show_default=False)
JSON = typer.Option(False, "--json", help="Print the result as JSON (no progress bars).")
WHAT = typer.Option(
    None,
    "--what",
    help="Results to download, comma-separated: pointcloud, depth, confidence, cameras, previews, metrics, "
    f"other or all (default {','.join(DEFAULT_WHAT)}).",
)
POLL = typer.Option(1.0, "--poll", min=0.05, help="Seconds between two looks at the job.")
TIMEOUT = typer.Option(None, "--timeout", min=0.0, help="Stop waiting after this many seconds (the job goes on).")


def _client(server: str | None, api_key: str | None) -> Nr2Client:
    config = ClientConfig.resolve(server, api_key)
    return Nr2Client(config, on_retry=lambda what, wait: say(f"retrying in {wait:.1f} s: {what}"))


def say(message: str) -> None:
    """A diagnostic line of text that may hold brackets (server messages, paths): not rich markup."""
    info(escape(message))


def parse_params(items: list[str] | None) -> JobParams:
    """``--param KEY=VALUE`` options as job parameters (VALUE is JSON when it parses, else text).

    Raises:
        typer.BadParameter: a malformed item or a value the parameters refuse.
    """
    raw: dict[str, object] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise typer.BadParameter(f"expected KEY=VALUE, got {item!r}", param_hint="--param")
        try:
            raw[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            raw[key.strip()] = value
    try:
        return JobParams.model_validate(raw)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(str(p) for p in e['loc']) or 'params'}: {e['msg']}" for e in exc.errors())
        raise typer.BadParameter(problems, param_hint="--param") from None


def _eta(seconds: float | None) -> str:
    """``m:ss`` or ``h:mm:ss``; ``?`` when unknown."""
    if seconds is None:
        return "?"
    minutes, secs = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


def job_line(job: Job) -> str:
    """One line about a job: status, stage, views, percent, ETA."""
    parts = [f"job {job.id}: {job.status}"]
    if not job.status.terminal or job.status == JobStatus.failed:
        parts.append(f"stage {job.stage}")
    if job.sfm is not None and job.stage == JobStage.sfm:
        parts.append(f"sfm {job.sfm.step}: {job.sfm.registered}/{job.sfm.photos} photos registered")
    elif job.views_total:
        parts.append(f"views {job.views_done}/{job.views_total}")
    parts.append(f"{job.percent:.0f} %")
    if job.status == JobStatus.running:
        parts.append(f"ETA {_eta(job.eta_seconds)}")
    return ", ".join(parts)


def metrics_lines(metrics: ReconstructionMetrics) -> list[str]:
    """A short summary of ``metrics.json``."""
    scene = metrics.scene
    missing = f" ({len(scene.missing_views)} without a depth map)" if scene.missing_views else ""
    lines = [f"views: {scene.views}{missing}", f"points: {scene.points if scene.points is not None else 'not fused'}"]
    lines += [f"WARNING: {warning}" for warning in metrics.warnings]
    if scene.depth_seconds is not None:
        per_view = scene.depth_seconds / max(scene.views, 1)
        lines.append(f"depth time: {scene.depth_seconds:.1f} s ({per_view:.2f} s per view)")
    if scene.fusion_seconds is not None:
        lines.append(f"fusion time: {scene.fusion_seconds:.1f} s")
    if metrics.depth is not None and metrics.depth.abs_rel is not None:
        d = metrics.depth
        lines.append(
            f"depth vs ground truth: abs rel {d.abs_rel:.4f}, within 1/2/5 %: {d.within_1pct:.1%} / "
            f"{d.within_2pct:.1%} / {d.within_5pct:.1%}, coverage {d.coverage:.1%}"
        )
    if metrics.points is not None:
        p = metrics.points
        accuracy = f"{p.accuracy:.4g}" if p.accuracy is not None else "n/a"
        lines.append(
            f"cloud vs ground truth: precision {p.precision:.1%}, recall {p.recall:.1%}, F-score {p.fscore:.3f} "
            f"at tau {p.tau:.4g}; accuracy {accuracy}, completeness {p.completeness:.4g}"
        )
    return lines


def _bytes_bar(quiet: bool) -> Progress:
    """A byte progress bar (upload or download) on stderr."""
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        DownloadColumn(),
        TransferSpeedColumn(),
        TimeRemainingColumn(),
        console=stderr,
        disable=quiet,
    )


def _wait(client: Nr2Client, job_id: str, poll: float, timeout: float | None, quiet: bool) -> Job:
    """Wait with a progress bar (views, stage, ETA) and the job's log lines on stderr."""
    with Progress(
        TextColumn("[bold]{task.fields[stage]:<8}"),
        BarColumn(),
        TextColumn("{task.fields[views]}"),
        TextColumn("{task.percentage:>3.0f} %"),
        TextColumn("ETA {task.fields[eta]}"),
        TimeElapsedColumn(),
        console=stderr,
        disable=quiet,
    ) as bar:
        task = bar.add_task("job", total=100.0, stage="", views="", eta="?")

        def on_update(job: Job, lines: list[LogLine]) -> None:
            if not quiet:
                for line in lines:
                    say(f"{line.time:%H:%M:%S} {line.level:<7} {line.message}")
            views = f"views {job.views_done}/{job.views_total}" if job.views_total else ""
            if job.sfm is not None and job.stage == JobStage.sfm:
                views = f"photos {job.sfm.registered}/{job.sfm.photos}"
            bar.update(task, completed=job.percent, stage=str(job.stage), views=views, eta=_eta(job.eta_seconds))

        return wait_for_job(
            client, job_id, poll_seconds=poll, timeout_seconds=timeout, on_update=on_update, on_trouble=say
        )


def _download(client: Nr2Client, job_id: str, out: Path, what: list[str] | None, quiet: bool) -> DownloadResult:
    kinds = parse_what(what or DEFAULT_WHAT)
    with _bytes_bar(quiet) as bar:
        task = bar.add_task("download", total=None)

        def on_plan(artifacts: list) -> None:
            bar.update(task, total=sum(a.size for a in artifacts))

        done = download_results(
            client,
            job_id,
            out,
            kinds,
            on_plan=on_plan,
            on_bytes=lambda n: bar.update(task, advance=n),
            everything_if_none=not what,
        )
    return done


def _report_download(done: DownloadResult) -> dict:
    """Print where the results are (and a metrics summary); return the same as data for --json."""
    data: dict = {
        "out_dir": str(done.out_dir),
        "files": [str(p) for p in done.files],
        "fetched": done.fetched,
        "missing": done.missing,
    }
    if done.missing:
        instead = "; downloaded all its results instead" if done.everything else ""
        say(f"the job has no {', '.join(done.missing)} results{instead}")
    if done.pointcloud is not None:
        data["pointcloud"] = str(done.pointcloud)
    if done.metrics is not None:
        try:
            metrics = ReconstructionMetrics.model_validate_json(done.metrics.read_text(encoding="utf-8"))
        except ValidationError as exc:
            say(f"{done.metrics}: not the metrics format this client knows ({exc.error_count()} problems); no summary")
        else:
            data["metrics"] = metrics.model_dump(mode="json")
            data["metrics_summary"] = metrics_lines(metrics)
    return data


def _print_download(data: dict) -> None:
    result(escape(f"{len(data['files'])} file(s) in {data['out_dir']} ({data['fetched']} downloaded now)"))
    for line in data.get("metrics_summary", []):
        result(f"  {line}")
    if "pointcloud" in data:
        result(escape(f"point cloud: {data['pointcloud']}"))


# --------------------------------------------------------------------------- commands


def submit_cmd(
    scene: Path = typer.Argument(
        ...,
        help="Scene folder (images/, cams/, pair.txt), a zip/tar archive of one, or a folder of JPEG/PNG photos "
        "without cameras (the server recovers them by structure from motion).",
    ),
    param: list[str] | None = typer.Option(
        None, "--param", "-p", help="Job parameter KEY=VALUE, repeatable (e.g. num_depth=128, views=[0,1,2])."
    ),
    wait: bool = typer.Option(False, "--wait", help="Wait for the job to finish (progress, stage, ETA)."),
    out: Path | None = typer.Option(None, "--out", "-o", help="With --wait: download the results here."),
    what: list[str] | None = WHAT,
    resume: bool = typer.Option(True, "--resume/--no-resume", help="Continue an interrupted upload of this scene."),
    workers: int = typer.Option(4, "--workers", min=1, max=32, help="Files uploaded in parallel."),
    poll: float = POLL,
    timeout: float | None = TIMEOUT,
    server: str | None = SERVER,
    api_key: str | None = API_KEY,
    as_json: bool = JSON,
) -> None:
    """Check a scene here, upload it (resumable, with retries) and queue a job; optionally wait and download."""
    params = parse_params(param)
    if out is not None and not wait:
        raise typer.BadParameter("--out needs --wait (or run `nr2 download JOB --out DIR` later)", param_hint="--out")
    bar = _bytes_bar(as_json)
    task = bar.add_task("upload", total=None)

    def on_plan(plan: UploadPlan) -> None:
        # The bar appears once the scene passed every local check and the server answered, never
        # before a validation error.
        bar.update(task, total=plan.bytes_to_send)
        bar.start()

    with _client(server, api_key) as client:
        try:
            submitted = submit_scene(
                client,
                scene,
                params,
                resume=resume,
                workers=workers,
                on_plan=on_plan,
                on_bytes=lambda n: bar.update(task, advance=n),
                on_message=say,
            )
        finally:
            bar.stop()
        job = submitted.job
        data: dict = {"job": job.model_dump(mode="json")}
        if submitted.plan is not None:
            plan = submitted.plan
            data["upload"] = {"files_sent": len(plan.to_send), "files_already_there": plan.already,
                              "bytes_sent": plan.bytes_to_send, "resumed": plan.resumed}  # fmt: skip
        if not as_json:
            result(f"job {job.id} {job.status}: {submitted.selected} of {submitted.views} views to reconstruct")
        if wait:
            job = _wait(client, job.id, poll, timeout, as_json)
            data["job"] = job.model_dump(mode="json")
            if job.status != JobStatus.succeeded:
                if as_json:
                    emit_json(data)
                check_outcome(job)
            if not as_json:
                result(job_line(job))
            if out is not None:
                data["download"] = _report_download(_download(client, job.id, out, what, as_json))
                if not as_json:
                    _print_download(data["download"])
        elif not as_json:
            result(f"follow it with: nr2 wait {job.id}")
    if as_json:
        emit_json(data)


def status_cmd(
    job_id: str = typer.Argument(..., help="The job id."),
    server: str | None = SERVER,
    api_key: str | None = API_KEY,
    as_json: bool = JSON,
) -> None:
    """Show a job's status, stage, progress, ETA and error."""
    with _client(server, api_key) as client:
        job = client.get_job(job_id)
    if as_json:
        emit_json(job.model_dump(mode="json"))
        return
    result(job_line(job))
    if job.error:
        result(escape(f"error: {job.error}"))
    t = job.timings
    if t.mean_view_seconds is not None:
        result(f"mean time per view: {t.mean_view_seconds:.2f} s")
    if t.total_seconds is not None:
        result(f"total time: {t.total_seconds:.1f} s")
    result(f"created {job.created_at:%Y-%m-%d %H:%M:%S}" + (f", expires {job.expires_at:%Y-%m-%d %H:%M}"
                                                             if job.expires_at else ""))  # fmt: skip


def wait_cmd(
    job_id: str = typer.Argument(..., help="The job id."),
    out: Path | None = typer.Option(None, "--out", "-o", help="Download the results here once it succeeded."),
    what: list[str] | None = WHAT,
    poll: float = POLL,
    timeout: float | None = TIMEOUT,
    server: str | None = SERVER,
    api_key: str | None = API_KEY,
    as_json: bool = JSON,
) -> None:
    """Wait for a job to end, with a progress bar; the exit code says how it ended."""
    with _client(server, api_key) as client:
        job = _wait(client, job_id, poll, timeout, as_json)
        data: dict = {"job": job.model_dump(mode="json")}
        if job.status == JobStatus.succeeded and out is not None:
            data["download"] = _report_download(_download(client, job.id, out, what, as_json))
    if as_json:
        emit_json(data)
    else:
        result(job_line(job))
        if "download" in data:
            _print_download(data["download"])
    check_outcome(job)


def download_cmd(
    job_id: str = typer.Argument(..., help="The job id."),
    out: Path = typer.Option(..., "--out", "-o", help="Folder to write the results into."),
    what: list[str] | None = WHAT,
    server: str | None = SERVER,
    api_key: str | None = API_KEY,
    as_json: bool = JSON,
) -> None:
    """Download a job's results (resumable; files already there with the right checksum are kept)."""
    with _client(server, api_key) as client:
        data = _report_download(_download(client, job_id, out, what, as_json))
    if as_json:
        emit_json(data)
    else:
        _print_download(data)


def cancel_cmd(
    job_id: str = typer.Argument(..., help="The job id."),
    server: str | None = SERVER,
    api_key: str | None = API_KEY,
    as_json: bool = JSON,
) -> None:
    """Cancel a job: at once when uploading or queued, after its current view when running."""
    with _client(server, api_key) as client:
        job = client.cancel(job_id)
    if as_json:
        emit_json(job.model_dump(mode="json"))
    elif job.status == JobStatus.canceled:
        result(f"job {job.id} canceled")
    else:
        result(f"job {job.id}: cancel requested; it stops after its current view")


def list_cmd(
    status: JobStatus | None = typer.Option(None, "--status", help="Only jobs in this status."),
    limit: int = typer.Option(20, "--limit", min=1, max=500, help="At most this many jobs."),
    offset: int = typer.Option(0, "--offset", min=0, help="Skip this many (newest first)."),
    server: str | None = SERVER,
    api_key: str | None = API_KEY,
    as_json: bool = JSON,
) -> None:
    """List your jobs, newest first."""
    with _client(server, api_key) as client:
        page = client.list_jobs(status, limit, offset)
    if as_json:
        emit_json(page.model_dump(mode="json"))
        return
    if not page.items:
        result("no jobs" + (f" in status {status}" if status else ""))
        return
    result(f"{'id':<32}  {'status':<9}  {'stage':<8}  {'views':>9}  {'%':>4}  created")
    for job in page.items:
        views = f"{job.views_done}/{job.views_total}"
        result(
            f"{job.id:<32}  {job.status:<9}  {job.stage:<8}  {views:>9}  {job.percent:4.0f}  "
            f"{job.created_at:%Y-%m-%d %H:%M:%S}"
        )
    if page.total > page.offset + len(page.items):
        result(f"... {page.total - page.offset - len(page.items)} more (use --offset)")


def register(app: typer.Typer) -> None:
    """Add the client commands."""
    app.command("submit")(submit_cmd)
    app.command("status")(status_cmd)
    app.command("wait")(wait_cmd)
    app.command("download")(download_cmd)
    app.command("cancel")(cancel_cmd)
    app.command("list")(list_cmd)
