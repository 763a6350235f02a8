"""``nr2 submit PHOTOS_DIR``: a plain folder of photos (no cameras) is sent as ``images/NAME`` for the
server's structure-from-motion stage; what is not a photo stays behind."""

from __future__ import annotations

import json
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from PIL import Image
from typer.testing import CliRunner

from api_schemas.jobs import Job, JobParams, JobStage, JobStatus, SfmStatus
from nr2_cli.app import build_app
from nr2_cli.commands.client import job_line
from nr2_cli.errors import EXIT_SCENE, classify


def _photos(folder: Path, count: int) -> Path:
    folder.mkdir()
    rng = np.random.default_rng(0)
    for k in range(count):
        Image.fromarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(folder / f"DSC_{k:03d}.png")
    (folder / "notes.txt").write_text("taken on the pier")
    return folder


def test_submit_a_plain_photo_folder(live_server, services, state_dir: Path, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.delenv("NR2_API_KEY", raising=False)
    photos = _photos(tmp_path / "pier", 3)
    res = CliRunner().invoke(
        build_app(), ["submit", str(photos), "--server", live_server.url, "--param", "sfm_max_dim=320", "--json"]
    )
    assert res.exit_code == 0, res.output
    job = json.loads(res.stdout)["job"]
    assert job["status"] == "queued" and job["input"]["views"] == 3 and job["params"]["sfm_max_dim"] == 320
    stored = sorted(f.path for f in services.store.files(job["id"]))
    assert stored == ["images/DSC_000.png", "images/DSC_001.png", "images/DSC_002.png"]


def test_submit_photos_refuses_views_and_too_few(live_server, state_dir: Path, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.delenv("NR2_API_KEY", raising=False)
    photos = _photos(tmp_path / "pier", 3)
    runner = CliRunner()
    res = runner.invoke(build_app(), ["submit", str(photos), "--server", live_server.url, "--param", "views=[0,1]"])
    assert classify(res.exception)[0] == EXIT_SCENE and "after structure from motion" in str(res.exception)
    few = _photos(tmp_path / "few", 2)
    res = runner.invoke(build_app(), ["submit", str(few), "--server", live_server.url])
    assert classify(res.exception) == (EXIT_SCENE, "structure from motion failed")
    assert "found 2 JPEG/PNG photo(s)" in str(res.exception)


def test_job_line_shows_sfm_progress_while_in_the_sfm_stage() -> None:
    now = datetime.now(UTC)
    job = Job(
        id="abc", status=JobStatus.running, stage=JobStage.sfm, params=JobParams(), views_total=5, percent=8.0,
        sfm=SfmStatus(step="mapping", photos=5, features_done=5, registered=3), created_at=now, updated_at=now,
    )  # fmt: skip
    assert "sfm mapping: 3/5 photos registered" in job_line(job) and "views" not in job_line(job)
    later = job.model_copy(update={"stage": JobStage.depth, "views_done": 2})
    assert "views 2/5" in job_line(later)
