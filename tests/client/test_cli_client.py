"""``nr2 submit|status|wait|download|cancel|list`` through CliRunner against the real API, parsing --json."""

from __future__ import annotations

import json
import socket
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from nr2_cli.app import build_app
from nr2_cli.commands.client import (
    EXIT_AUTH,
    EXIT_JOB_CANCELED,
    EXIT_JOB_FAILED,
    EXIT_UNREACHABLE,
    EXIT_WAIT_TIMEOUT,
    job_line,
    metrics_lines,
)
from nr2_cli.errors import EXIT_SCENE, classify

FAST = ["--param", "num_depth=8", "--param", "max_dim=64"]


@pytest.fixture
def runner(state_dir: Path, monkeypatch: pytest.MonkeyPatch) -> CliRunner:
    monkeypatch.delenv("NR2_SERVER", raising=False)
    monkeypatch.delenv("NR2_API_KEY", raising=False)
    monkeypatch.setenv("NR2_CLIENT_RETRIES", "2")
    return CliRunner()


def flat(text: str) -> str:
    """The words of a (rich-boxed, wrapped) message on one line."""
    return " ".join(text.replace("│", " ").split())


def invoke(runner: CliRunner, *args: str, env: dict[str, str] | None = None):
    return runner.invoke(build_app(), list(args), env=env)


def test_submit_wait_download_json(runner, live_server, background_worker, scene: Path, tmp_path: Path) -> None:
    res = invoke(
        runner, "submit", str(scene), "--server", live_server.url, *FAST, "--wait", "--poll", "0.05",
        "--out", str(tmp_path / "out"), "--what", "depth,confidence", "--json",
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert data["job"]["status"] == "succeeded" and data["job"]["views_done"] == 3
    assert data["upload"]["files_sent"] == len([p for p in scene.rglob("*") if p.is_file()])
    files = sorted(Path(p).relative_to(tmp_path / "out").as_posix() for p in data["download"]["files"])
    assert files == [f"{kind}/{i:08d}.pfm" for kind in ("confidence", "depths") for i in range(3)]
    assert all(Path(p).is_file() for p in data["download"]["files"])


def test_submit_human_output_and_env_server(runner, live_server, scene: Path) -> None:
    res = invoke(runner, "submit", str(scene), *FAST, env={"NR2_SERVER": live_server.url})
    assert res.exit_code == 0, res.output
    job_id = res.stdout.split()[1]
    assert f"job {job_id} queued: 3 of 3 views to reconstruct" in res.stdout
    assert f"follow it with: nr2 wait {job_id}" in res.stdout
    res = invoke(runner, "status", job_id, "--json", env={"NR2_SERVER": live_server.url})
    assert json.loads(res.stdout)["status"] == "queued"
    res = invoke(runner, "list", "--server", live_server.url)
    assert job_id in res.stdout and "queued" in res.stdout


def test_params_are_validated_before_anything_happens(runner, live_server, scene: Path) -> None:
    res = invoke(runner, "submit", str(scene), "--server", live_server.url, "--param", "num_depth=4")
    assert res.exit_code == 2 and "--param: num_depth: Input should be greater than or equal to 8" in flat(res.output)
    res = invoke(runner, "submit", str(scene), "--server", live_server.url, "--param", "colour=red")
    assert res.exit_code == 2 and "colour: Extra inputs are not permitted" in flat(res.output)
    res = invoke(runner, "submit", str(scene), "--server", live_server.url, *FAST, "--param", "views=[2,0]", "--json")
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["job"]["params"]["views"] == [0, 2]


def test_invalid_scene_exits_with_the_scene_code(runner, live_server, scene: Path) -> None:
    (scene / "pair.txt").write_text("3\n0\n1 1 1.0\n")
    res = invoke(runner, "submit", str(scene), "--server", live_server.url)
    assert classify(res.exception) == (EXIT_SCENE, "bad scene")
    assert "pair.txt" in str(res.exception)


def test_cancel_then_wait_says_canceled(runner, live_server, scene: Path) -> None:
    res = invoke(runner, "submit", str(scene), "--server", live_server.url, *FAST, "--json")
    job_id = json.loads(res.stdout)["job"]["id"]
    res = invoke(runner, "wait", job_id, "--server", live_server.url, "--timeout", "0.2", "--poll", "0.05")
    assert classify(res.exception) == (EXIT_WAIT_TIMEOUT, "still running")
    res = invoke(runner, "cancel", job_id, "--server", live_server.url, "--json")
    assert res.exit_code == 0 and json.loads(res.stdout)["status"] == "canceled"
    res = invoke(runner, "wait", job_id, "--server", live_server.url, "--json")
    assert classify(res.exception) == (EXIT_JOB_CANCELED, "job canceled")
    assert json.loads(res.stdout)["job"]["status"] == "canceled"
    res = invoke(runner, "list", "--server", live_server.url, "--status", "canceled", "--json")
    assert [j["id"] for j in json.loads(res.stdout)["items"]] == [job_id]


def test_failed_job_exit_code_and_server_error_text(
    runner, live_server, fake_queue, services, scene: Path, tmp_path: Path
) -> None:
    from worker.engine import Engine
    from worker.pipeline import WorkerContext, run_job

    res = invoke(runner, "submit", str(scene), "--server", live_server.url, *FAST, "--json")
    job_id = json.loads(res.stdout)["job"]["id"]
    broken = WorkerContext(services.settings, services.store, services.storage, Engine(tmp_path / "gone.pt", "cpu"))
    fake_queue.drain(lambda jid, stop: run_job(jid, broken, stop))
    res = invoke(runner, "wait", job_id, "--server", live_server.url)
    assert classify(res.exception) == (EXIT_JOB_FAILED, "job failed")
    assert "gone.pt" in str(res.exception) and f"job {job_id}: failed" in res.stdout
    res = invoke(runner, "status", job_id, "--server", live_server.url)
    assert "error: CheckpointError" in res.stdout


def test_unreachable_server_and_bad_key_through_main(
    runner, live_server, services, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    from nr2_cli import app as app_module

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    monkeypatch.setattr(sys, "argv", ["nr2", "list", "--server", f"http://127.0.0.1:{port}"])
    with pytest.raises(SystemExit) as exit_info:
        app_module.main()
    assert exit_info.value.code == EXIT_UNREACHABLE
    err = capsys.readouterr().err
    assert "error (server unreachable): cannot reach the nr2 server" in err and "retrying in" in err

    services.keys.create("tests")
    monkeypatch.setattr(sys, "argv", ["nr2", "list", "--server", live_server.url, "--api-key", "nr2_wrong"])
    with pytest.raises(SystemExit) as exit_info:
        app_module.main()
    assert exit_info.value.code == EXIT_AUTH
    assert "error (not authorized)" in capsys.readouterr().err


def test_every_failure_kind_has_its_own_exit_code() -> None:
    from nr2_cli.commands.client import CLIENT_EXIT_CODES
    from nr2_cli.errors import ERROR_TABLE

    codes = {kind: code for kind, code, _ in CLIENT_EXIT_CODES}
    # One code per kind a script may act on (LimitExceeded and RequestRejected: both "the server refuses").
    distinct = {code for kind, code in codes.items() if kind.__name__ != "LimitExceeded"}
    assert len(distinct) == len(codes) - 1
    engine_codes = {code for kind, code, _ in ERROR_TABLE if kind.__module__.startswith("mvs")}
    assert not distinct & (engine_codes | {0, 1, 2}), "client codes collide with engine or usage codes"


def test_not_found_and_refused_requests_through_main(
    live_server, scene: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    from nr2_cli import app as app_module
    from nr2_cli.commands.client import EXIT_NOT_FOUND, EXIT_REJECTED

    def main(*args: str) -> int:
        monkeypatch.setattr(sys, "argv", ["nr2", *args, "--server", live_server.url])
        try:
            app_module.main()
        except SystemExit as exc:
            return int(exc.code or 0)
        return 0

    unknown = "0123456789abcdef0123456789abcdef"
    assert main("status", unknown) == EXIT_NOT_FOUND
    captured = capsys.readouterr()
    assert captured.out == "" and f"error (not found): GET /jobs/{unknown} -> HTTP 404" in captured.err
    assert f"job {unknown} not found" in captured.err
    assert main("status", unknown, "--json") == EXIT_NOT_FOUND  # with --json the error is JSON on stdout
    error = json.loads(capsys.readouterr().out)["error"]
    assert error["kind"] == "not found" and error["exit_code"] == EXIT_NOT_FOUND
    assert f"GET /jobs/{unknown} -> HTTP 404" in error["message"] and f"job {unknown} not found" in error["message"]
    job_id = json.loads(invoke(CliRunner(), "submit", str(scene), "--server", live_server.url, *FAST, "--json")
                        .stdout)["job"]["id"]  # fmt: skip
    assert main("cancel", job_id) == 0
    capsys.readouterr()
    assert main("cancel", job_id) == EXIT_REJECTED
    assert f"job {job_id} is already canceled; there is nothing to cancel" in capsys.readouterr().err


def test_api_key_from_the_flag_or_the_environment(runner, live_server, services) -> None:
    _, key = services.keys.create("ci")
    missing = invoke(runner, "list", "--server", live_server.url)
    assert classify(missing.exception) == (EXIT_AUTH, "not authorized")
    assert "give an API key with --api-key or NR2_API_KEY" in str(missing.exception)
    by_flag = invoke(runner, "list", "--server", live_server.url, "--api-key", key, "--json")
    assert by_flag.exit_code == 0 and json.loads(by_flag.stdout)["total"] == 0
    by_env = invoke(runner, "list", "--json", env={"NR2_SERVER": live_server.url, "NR2_API_KEY": key})
    assert by_env.exit_code == 0 and json.loads(by_env.stdout)["items"] == []
    wrong = invoke(runner, "list", env={"NR2_SERVER": live_server.url, "NR2_API_KEY": "nr2_0000_bad"})
    assert classify(wrong.exception) == (EXIT_AUTH, "not authorized") and "was refused" in str(wrong.exception)


def test_download_command_resumes_and_summarises(runner, live_server, run_queued, scene: Path, tmp_path: Path) -> None:
    res = invoke(runner, "submit", str(scene), "--server", live_server.url, *FAST, "--json")
    job_id = json.loads(res.stdout)["job"]["id"]
    run_queued()
    out = tmp_path / "results"
    res = invoke(runner, "download", job_id, "--server", live_server.url, "--out", str(out), "--what", "all")
    assert res.exit_code == 0, res.output
    assert (out / "depths" / "00000000.pfm").is_file() and "downloaded now" in res.stdout
    res = invoke(runner, "download", job_id, "--server", live_server.url, "-o", str(out), "--what", "all", "--json")
    data = json.loads(res.stdout)
    assert data["fetched"] == 0 and len(data["files"]) >= 9
    res = invoke(runner, "download", job_id, "--server", live_server.url, "-o", str(out), "--what", "colour")
    assert res.exit_code != 0 and "unknown result 'colour'" in str(res.exception)


def test_summaries() -> None:
    from datetime import UTC, datetime

    from api_schemas.jobs import Job, JobParams, JobStage, JobStatus
    from api_schemas.metrics import DepthMetrics, PointMetrics, ReconstructionMetrics, SceneMetrics

    now = datetime.now(UTC)
    job = Job(
        id="abc", status=JobStatus.running, stage=JobStage.depth, params=JobParams(), views_total=10,
        views_done=4, percent=35.2, eta_seconds=3725, created_at=now, updated_at=now,
    )  # fmt: skip
    assert job_line(job) == "job abc: running, stage depth, views 4/10, 35 %, ETA 1:02:05"
    scene = SceneMetrics(views=3, missing_views=[2], points=1234, fusion_seconds=1.5, depth_seconds=6.0)
    metrics = ReconstructionMetrics(views=[], scene=scene, fusion=None, depth=None, points=None)
    assert metrics_lines(metrics) == [
        "views: 3 (1 without a depth map)",
        "points: 1234",
        "depth time: 6.0 s (2.00 s per view)",
        "fusion time: 1.5 s",
    ]
    depth = DepthMetrics(pixels=100, coverage=0.9, abs_rel=0.0312, within_1pct=0.25, within_2pct=0.5, within_5pct=0.875)
    points = PointMetrics(
        tau=0.01, cap=0.1, voxel=None, reconstruction_points=200, gt_points=400, accuracy=0.004,
        completeness=0.0125, overall=0.00825, precision=0.8, recall=0.25, fscore=2 * 0.8 * 0.25 / 1.05,
    )  # fmt: skip
    quality = ReconstructionMetrics(views=[], scene=scene, fusion=None, depth=depth, points=points)
    assert metrics_lines(quality)[-2:] == [
        "depth vs ground truth: abs rel 0.0312, within 1/2/5 %: 25.0% / 50.0% / 87.5%, coverage 90.0%",
        "cloud vs ground truth: precision 80.0%, recall 25.0%, F-score 0.381 at tau 0.01; "
        "accuracy 0.004, completeness 0.0125",
    ]
