"""The client library against the real API (uvicorn in a thread) and the real worker pipeline.

Faults are injected between the client and the real server by :class:`FaultyTransport`, which
forwards every request it does not break.
"""

from __future__ import annotations

import hashlib
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest

from api_schemas.jobs import JobParams, JobStatus
from mvs.errors import CameraError, SceneError
from nr2_client import (
    AuthError,
    ClientConfig,
    ClientError,
    DownloadError,
    JobFailed,
    LimitExceeded,
    NotFoundError,
    Nr2Client,
    RequestRejected,
    ServerUnreachable,
    WaitTimeout,
    check_outcome,
    download_results,
    parse_what,
    submit_scene,
    wait_for_job,
)
from nr2_client.local_scene import is_scene_file, open_scene
from nr2_client.retry import RetryPolicy, parse_retry_after
from nr2_client.upload_state import load_state, state_path

PARAMS = JobParams(num_depth=8, max_dim=64)
FAST_RETRY = RetryPolicy(attempts=3, base_seconds=0.01, max_seconds=0.05)


class FaultyTransport(httpx.BaseTransport):
    """Forwards to the real server unless ``decide(request)`` returns an exception to raise or a
    response to answer with; ``mangle(request, response)`` may replace real responses."""

    def __init__(
        self,
        decide: Callable[[httpx.Request], Exception | httpx.Response | None] = lambda r: None,
        mangle: Callable[[httpx.Request, httpx.Response], httpx.Response] | None = None,
    ) -> None:
        self.inner = httpx.HTTPTransport()
        self.decide = decide
        self.mangle = mangle
        self.requests: list[httpx.Request] = []

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        outcome = self.decide(request)
        if isinstance(outcome, Exception):
            raise outcome
        if isinstance(outcome, httpx.Response):
            return outcome
        response = self.inner.handle_request(request)
        if self.mangle is not None:
            response.read()
            return self.mangle(request, response)
        return response

    def close(self) -> None:
        self.inner.close()


class HalfThenReset(httpx.SyncByteStream):
    """A response body that stops half way with a connection error."""

    def __init__(self, body: bytes) -> None:
        self.body = body

    def __iter__(self) -> Iterator[bytes]:
        yield self.body[: len(self.body) // 2]
        raise httpx.ReadError("connection reset mid-body (test)")


def make_client(url: str, state_dir: Path, transport: httpx.BaseTransport | None = None, **kwargs) -> Nr2Client:
    config = ClientConfig(url, state_dir=state_dir, retry=kwargs.pop("retry", FAST_RETRY), **kwargs)
    http = httpx.Client(base_url=url, transport=transport) if transport is not None else None
    return Nr2Client(config, http=http, sleep=lambda s: None)


def test_submit_wait_download(live_server, background_worker, scene: Path, state_dir: Path, tmp_path: Path) -> None:
    sent: list[int] = []
    with make_client(live_server.url, state_dir) as client:
        submitted = submit_scene(client, scene, PARAMS, on_bytes=sent.append)
        assert submitted.job.status in (JobStatus.queued, JobStatus.running, JobStatus.succeeded)
        assert submitted.plan is not None and not submitted.plan.resumed
        assert (
            sum(sent) == submitted.plan.bytes_to_send == sum(p.stat().st_size for p in scene.rglob("*") if p.is_file())
        )
        job = check_outcome(wait_for_job(client, submitted.job.id, poll_seconds=0.05))
        assert job.status == JobStatus.succeeded and job.views_done == job.views_total == 3
        done = download_results(client, job.id, tmp_path / "out", parse_what(["depth", "confidence", "pointcloud"]))
        artifacts = {a.name: a for a in client.artifacts(job.id)}
    assert sorted(p.relative_to(tmp_path / "out").as_posix() for p in done.files) == sorted(
        n for n, a in artifacts.items() if a.kind in ("depth", "confidence", "pointcloud")
    )
    for path in done.files:
        name = path.relative_to(tmp_path / "out").as_posix()
        assert hashlib.sha256(path.read_bytes()).hexdigest() == artifacts[name].sha256
    assert (done.pointcloud is None) == ("pointcloud" in done.missing)
    with make_client(live_server.url, state_dir) as client:
        with pytest.raises(ClientError, match=f"job {job.id} has no results of the kinds asked for \\(nothing\\)"):
            download_results(client, job.id, tmp_path / "none", frozenset({"nothing"}))
        every = download_results(client, job.id, tmp_path / "all", frozenset({"nothing"}), everything_if_none=True)
    assert every.everything and every.missing == ["nothing"] and len(every.files) == len(artifacts)
    assert not list(state_dir.glob("*.json")), "a committed upload leaves no resume state"


def test_local_validation_refuses_before_any_request(live_server, scene: Path, state_dir: Path) -> None:
    (scene / "cams" / "00000001_cam.txt").unlink()
    transport = FaultyTransport()
    with make_client(live_server.url, state_dir, transport) as client:
        with pytest.raises(SceneError, match="00000001.png: image has no camera file"):
            submit_scene(client, scene, PARAMS)
    assert transport.requests == []


def test_bad_camera_is_named_with_its_line(live_server, scene: Path, state_dir: Path) -> None:
    cam = scene / "cams" / "00000002_cam.txt"
    cam.write_text(cam.read_text().replace("intrinsic", "intrinsic\n0 0 0\n0 0 0\n0 0 0\n\nignored", 1))
    with make_client(live_server.url, state_dir) as client, pytest.raises(CameraError, match="00000002_cam.txt"):
        submit_scene(client, scene, PARAMS)


def test_views_selection_is_checked_like_the_server(live_server, scene: Path, state_dir: Path) -> None:
    with make_client(live_server.url, state_dir) as client:
        with pytest.raises(SceneError, match=r"requested view\(s\) 7 are not in the scene"):
            submit_scene(client, scene, JobParams(num_depth=8, views=[0, 7]))


def test_interrupted_upload_resumes_file_by_file(live_server, scene: Path, state_dir: Path) -> None:
    puts: list[str] = []

    def drop_after_three_files(request: httpx.Request) -> Exception | None:
        if request.method == "PUT":
            puts.append(request.url.path)
            if len(puts) > 3:
                return httpx.ConnectError("connection reset (test)")
        return None

    broken = make_client(live_server.url, state_dir, FaultyTransport(drop_after_three_files))
    with broken, pytest.raises(ServerUnreachable, match="cannot reach the nr2 server"):
        submit_scene(broken, scene, PARAMS, workers=1)
    state = load_state(state_path(state_dir, live_server.url, scene, PARAMS))
    assert state is not None and state.job_id is not None
    messages: list[str] = []
    with make_client(live_server.url, state_dir) as client:
        assert client.get_job(state.job_id).status == JobStatus.uploading
        result = submit_scene(client, scene, PARAMS, on_message=messages.append, workers=1)
        files = client.list_files(result.job.id)
    assert result.job.id == state.job_id and result.plan is not None and result.plan.resumed
    assert result.plan.already == 3 and len(result.plan.to_send) == len(files) - 3
    assert result.job.status == JobStatus.queued
    assert any("resuming the upload" in m for m in messages)


def test_lost_create_answer_is_recovered_by_the_idempotency_key(live_server, scene: Path, state_dir: Path) -> None:
    creates: list[str | None] = []

    def lose_first_create_answer(request: httpx.Request) -> Exception | None:
        if request.method == "POST" and request.url.path == "/jobs":
            creates.append(request.headers.get("idempotency-key"))
        return None

    class LoseAnswer(FaultyTransport):
        def handle_request(self, request: httpx.Request) -> httpx.Response:
            response = super().handle_request(request)
            if request.method == "POST" and request.url.path == "/jobs" and len(creates) == 1:
                response.read()
                raise httpx.ReadError("connection lost before the answer (test)")
            return response

    with make_client(live_server.url, state_dir, LoseAnswer(lose_first_create_answer)) as client:
        result = submit_scene(client, scene, PARAMS)
        page = client.list_jobs()
    assert len(creates) == 2 and creates[0] == creates[1] and creates[0]
    assert page.total == 1 and page.items[0].id == result.job.id


def test_retries_back_off_and_honour_retry_after(live_server, state_dir: Path) -> None:
    failures = {"n": 0}

    def two_failures(request: httpx.Request) -> Exception | httpx.Response | None:
        failures["n"] += 1
        if failures["n"] == 1:
            return httpx.ConnectError("refused (test)")
        if failures["n"] == 2:
            return httpx.Response(503, headers={"Retry-After": "0"}, json={"detail": "busy"})
        return None

    waits: list[float] = []
    notices: list[str] = []
    config = ClientConfig(live_server.url, state_dir=state_dir, retry=RetryPolicy(attempts=3, jitter=0.0))
    client = Nr2Client(
        config,
        http=httpx.Client(base_url=live_server.url, transport=FaultyTransport(two_failures)),
        sleep=waits.append,
        on_retry=lambda what, wait: notices.append(what),
    )
    with client:
        assert client.health().status == "ok"
    assert waits == [0.5, 0.0]  # backoff for the refused connection, then the server's Retry-After
    assert "ConnectError" in notices[0] and "HTTP 503" in notices[1]
    assert RetryPolicy(jitter=0.0).delay(4) == 4.0 and RetryPolicy(jitter=0.0, max_seconds=3.0).delay(9) == 3.0
    assert parse_retry_after("Wed, 21 Oct 2015 07:28:00 GMT") == 0.0  # a date in the past


def test_unreachable_server_message(state_dir: Path) -> None:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]  # closed again: nothing listens there
    with make_client(f"http://127.0.0.1:{port}", state_dir) as client:
        # A refused connection gives up after RetryPolicy.connect_attempts (2), not after every retry.
        with pytest.raises(ServerUnreachable, match=r"127.0.0.1:\d+ .*after 2 tries.*nr2 serve.*NR2_SERVER"):
            client.health()


def test_api_key_required_once_a_key_exists(live_server, services, state_dir: Path) -> None:
    _, key = services.keys.create("tests")
    with make_client(live_server.url, state_dir) as client, pytest.raises(AuthError, match="HTTP 401.*--api-key"):
        client.list_jobs()
    with make_client(live_server.url, state_dir, api_key="nr2_bad_key") as client:
        with pytest.raises(AuthError, match="refused"):
            client.list_jobs()
    with make_client(live_server.url, state_dir, api_key=key) as client:
        assert client.list_jobs().total == 0


def test_server_errors_carry_the_problem_detail(live_server, scene: Path, state_dir: Path) -> None:
    with make_client(live_server.url, state_dir) as client:
        with pytest.raises(NotFoundError, match="HTTP 404.*job nope not found") as info:
            client.get_job("nope")
        assert info.value.problem is not None and info.value.problem.status == 404
        job = client.create_job(PARAMS)
        with pytest.raises(RequestRejected, match="HTTP 422.*has no files"):
            client.commit(job.id)
        assert client.cancel(job.id).status == JobStatus.canceled
        with pytest.raises(RequestRejected, match="HTTP 409.*already canceled"):
            client.cancel(job.id)


def test_scene_larger_than_the_server_accepts(live_server, tmp_path: Path, state_dir: Path) -> None:
    from svc_helpers import scene_dir

    big = scene_dir(tmp_path / "big", views=9)  # the test server accepts 8 views
    with make_client(live_server.url, state_dir) as client:
        with pytest.raises(LimitExceeded, match=r"9 views \(the server accepts 8\); nothing was sent"):
            submit_scene(client, big, PARAMS)
        assert client.list_jobs().total == 0


def test_archive_with_a_top_folder_and_extra_files(live_server, scene: Path, state_dir: Path, tmp_path: Path) -> None:
    (scene / "import.json").write_text("{}")
    archive = tmp_path / "scene.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        for path in sorted(scene.rglob("*")):
            if path.is_file():
                zf.write(path, "myscene/" + path.relative_to(scene).as_posix())
        zf.writestr("__MACOSX/._pair.txt", b"junk")
    messages: list[str] = []
    with make_client(live_server.url, state_dir) as client:
        result = submit_scene(client, archive, PARAMS, on_message=messages.append)
        files = {f.path for f in client.list_files(result.job.id)}
    assert result.job.status == JobStatus.queued and "import.json" not in files and "pair.txt" in files
    assert any("import.json" in m for m in messages)
    evil = tmp_path / "evil.zip"
    with zipfile.ZipFile(evil, "w") as zf:
        zf.writestr("../outside.txt", b"x")
    with pytest.raises(SceneError, match="unsafe path"):
        open_scene(evil)
    assert is_scene_file("images/00000003.JPG") and not is_scene_file("images/sub/00000003.jpg")


def test_failed_job_reports_the_server_error(live_server, fake_queue, services, scene: Path, state_dir: Path) -> None:
    from worker.engine import Engine
    from worker.pipeline import WorkerContext, run_job

    broken = WorkerContext(services.settings, services.store, services.storage, Engine(scene / "none.pt", "cpu"))
    with make_client(live_server.url, state_dir) as client:
        job_id = submit_scene(client, scene, PARAMS).job.id
        fake_queue.drain(lambda jid, stop: run_job(jid, broken, stop))
        job = wait_for_job(client, job_id, poll_seconds=0.01)
    assert job.status == JobStatus.failed
    with pytest.raises(JobFailed, match=f"job {job_id} failed: .*none.pt"):
        check_outcome(job)


def test_wait_gives_up_after_its_timeout_and_survives_outages(live_server, scene: Path, state_dir: Path) -> None:
    polls = {"n": 0}

    def outage(request: httpx.Request) -> httpx.Response | None:
        if request.method != "GET" or request.url.path.count("/") != 2:  # only GET /jobs/{id}
            return None
        polls["n"] += 1
        return httpx.Response(503, json={"detail": "restarting"}) if polls["n"] in (2, 3) else None

    troubles: list[str] = []
    clock = iter(range(1000))
    with make_client(live_server.url, state_dir, FaultyTransport(outage), retry=RetryPolicy(attempts=1)) as client:
        job_id = submit_scene(client, scene, PARAMS).job.id  # queued; no worker runs it
        with pytest.raises(WaitTimeout, match=f"job {job_id} is still queued .*nr2 wait {job_id}"):
            wait_for_job(
                client,
                job_id,
                timeout_seconds=5,
                on_trouble=troubles.append,
                clock=lambda: next(clock),
                sleep=lambda s: None,
            )
    assert len(troubles) == 2 and "HTTP 503" in troubles[0]


def test_download_resumes_a_partial_file_and_checks_it(
    live_server, run_queued, scene: Path, state_dir: Path, tmp_path: Path
) -> None:
    with make_client(live_server.url, state_dir) as client:
        job_id = submit_scene(client, scene, PARAMS).job.id
        run_queued()
        artifact = next(a for a in client.artifacts(job_id) if a.kind == "depth")
        whole = tmp_path / "whole.pfm"
        assert client.download_artifact(job_id, artifact, whole) is True
    data = whole.read_bytes()
    dest = tmp_path / "out" / artifact.name
    dest.parent.mkdir(parents=True)
    dest.with_name(dest.name + ".part").write_bytes(data[:5000])
    transport = FaultyTransport()
    progress: list[int] = []
    with make_client(live_server.url, state_dir, transport) as client:
        assert client.download_artifact(job_id, artifact, dest, progress.append) is True
        assert dest.read_bytes() == data and sum(progress) == len(data)
        assert transport.requests[-1].headers["range"] == "bytes=5000-"
        assert client.download_artifact(job_id, artifact, dest) is False  # complete: not fetched again

    def corrupt(request: httpx.Request, response: httpx.Response) -> httpx.Response:
        return httpx.Response(response.status_code, headers=response.headers, content=bytes(len(response.content)))

    dest.unlink()
    with make_client(live_server.url, state_dir, FaultyTransport(mangle=corrupt)) as client:
        with pytest.raises(DownloadError, match="do not match the server's SHA-256"):
            client.download_artifact(job_id, artifact, dest)
    assert not dest.exists()


def test_download_interrupted_mid_body_continues_with_a_range(
    live_server, run_queued, scene: Path, state_dir: Path, tmp_path: Path
) -> None:
    with make_client(live_server.url, state_dir) as client:
        job_id = submit_scene(client, scene, PARAMS).job.id
        run_queued()
        artifact = next(a for a in client.artifacts(job_id) if a.kind == "confidence")

    class CutOnce(FaultyTransport):
        """Sends half of the first artifact body, then breaks the connection."""

        cut = False

        def handle_request(self, request: httpx.Request) -> httpx.Response:
            response = super().handle_request(request)
            if "/artifacts/" not in request.url.path or self.cut:
                return response
            self.cut = True
            body = response.read()
            return httpx.Response(200, headers=response.headers, stream=HalfThenReset(body))

    transport = CutOnce()
    with make_client(live_server.url, state_dir, transport) as client:
        assert client.download_artifact(job_id, artifact, tmp_path / "c.pfm") is True
    assert hashlib.sha256((tmp_path / "c.pfm").read_bytes()).hexdigest() == artifact.sha256
    ranges = [r.headers.get("range") for r in transport.requests if "/artifacts/" in r.url.path]
    assert ranges[0] is None and ranges[1] == f"bytes={artifact.size // 2}-"
