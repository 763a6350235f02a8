"""``nr2 submit PHOTOS_DIR``: a plain folder of photos (no cameras) is sent as ``images/NAME`` for the
server's structure-from-motion stage; what is not a photo stays behind."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image
from typer.testing import CliRunner

from nr2_cli.app import build_app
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
