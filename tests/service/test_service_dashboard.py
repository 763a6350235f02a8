"""The dashboard's server side: the static files at / (or a 503 problem when not built), and the
inspect routes (input files, the decimated cloud, cameras, depth error maps) on a job run by the real
worker pipeline with the fake queue."""

from __future__ import annotations

import io
import re
from pathlib import Path

import numpy as np
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from svc_helpers import scene_dir, scene_files, upload, zip_bytes

from mvs.io.cams import read_cam
from mvs.io.ply import read_ply, write_ply
from service.api.dashboard import mount_dashboard
from service.api.problems import install_problem_handlers
from service.inspection import decimate_cloud

PARAMS = {"num_depth": 16, "max_dim": 64}
GT_DEPTH = 3.0  # the factory's ground truth is this constant depth


@pytest.fixture
def gt_job(client: TestClient, tmp_path: Path, run_queued) -> tuple[str, Path]:
    scene = scene_dir(tmp_path / "gt_scene", with_gt=True)
    # A ground-truth cloud with an extent (the factory's is one repeated point).
    rng = np.random.default_rng(3)
    write_ply(scene / "gt_points.ply", rng.normal(size=(200, 3)), rng.integers(0, 255, (200, 3), dtype=np.uint8))
    response = upload(client, zip_bytes(scene_files(scene)), PARAMS)
    assert response.status_code == 202, response.text
    run_queued()
    job_id = response.json()["id"]
    assert client.get(f"/jobs/{job_id}").json()["status"] == "succeeded"
    return job_id, scene


def _ply(data: bytes, tmp_path: Path, name: str):
    path = tmp_path / name
    path.write_bytes(data)
    return read_ply(path)


def test_root_serves_the_built_page_and_assets(tmp_path: Path) -> None:
    folder = tmp_path / "dashboard"
    (folder / "assets").mkdir(parents=True)
    (folder / "index.html").write_text("<!doctype html><title>nr2 dashboard</title>")
    (folder / "assets" / "app.js").write_text("console.log('nr2')")
    app = FastAPI()
    install_problem_handlers(app)
    mount_dashboard(app, folder)
    with TestClient(app) as client:
        page = client.get("/")
        assert page.status_code == 200 and "nr2 dashboard" in page.text
        assert page.headers["content-type"].startswith("text/html")
        assert client.get("/assets/app.js").text == "console.log('nr2')"
        assert client.get("/assets/missing.js").status_code == 404


def test_root_without_a_build_says_how_to_build(tmp_path: Path) -> None:
    app = FastAPI()
    install_problem_handlers(app)
    mount_dashboard(app, tmp_path / "never_built")
    with TestClient(app) as client:
        response = client.get("/")
        assert response.status_code == 503
        assert response.headers["content-type"].startswith("application/problem+json")
        assert "setup.sh" in response.json()["detail"] and "not built" in response.json()["detail"]


def test_dashboard_does_not_shadow_the_api(client: TestClient) -> None:
    assert client.get("/healthz").json()["status"] == "ok"
    assert client.get("/jobs").status_code == 200
    paths = client.get("/openapi.json").json()["paths"]
    assert "/" not in paths and "/jobs/{job_id}/cloud" in paths


def test_input_files_are_served_as_uploaded(client: TestClient, gt_job) -> None:
    job_id, scene = gt_job
    image = client.get(f"/jobs/{job_id}/inputs/images/00000000.png")
    assert image.status_code == 200 and image.headers["content-type"] == "image/png"
    assert image.content == (scene / "images" / "00000000.png").read_bytes()
    cached = client.get(f"/jobs/{job_id}/inputs/images/00000000.png", headers={"If-None-Match": image.headers["etag"]})
    assert cached.status_code == 304
    missing = client.get(f"/jobs/{job_id}/inputs/images/00000099.png")
    assert missing.status_code == 404 and "00000099" in missing.json()["detail"]
    assert client.get("/jobs/nojob/inputs/pair.txt").status_code == 404


def test_cloud_is_decimated_to_the_budget(client: TestClient, gt_job, tmp_path: Path) -> None:
    job_id, scene = gt_job
    # The untrained test network fuses few points; the scene's ground-truth cloud has 200 real ones.
    full = read_ply(scene / "gt_points.ply")
    budget = 50
    small = client.get(f"/jobs/{job_id}/cloud", params={"source": "gt", "max_points": budget})
    assert small.status_code == 200
    assert small.headers["x-points-total"] == str(len(full)) and small.headers["x-points-kept"] == str(budget)
    part = _ply(small.content, tmp_path, "part.ply")
    assert len(part) == budget
    # A subset of the real points with their colours, the same subset every time.
    rows = {tuple(p) + tuple(c) for p, c in zip(full.points.tolist(), full.colours.tolist(), strict=True)}
    assert all(tuple(p) + tuple(c) in rows for p, c in zip(part.points.tolist(), part.colours.tolist(), strict=True))
    again = client.get(f"/jobs/{job_id}/cloud", params={"source": "gt", "max_points": budget})
    assert again.content == small.content
    whole = _ply(client.get(f"/jobs/{job_id}/cloud", params={"source": "gt"}).content, tmp_path, "all.ply")
    assert np.array_equal(whole.points, full.points)
    # The fused cloud: the same points as the PLY download when within the budget.
    fused = _ply(client.get(f"/jobs/{job_id}/pointcloud").content, tmp_path, "fused.ply")
    answer = client.get(f"/jobs/{job_id}/cloud")
    assert answer.headers["x-points-total"] == str(len(fused))
    assert np.array_equal(_ply(answer.content, tmp_path, "fused_cloud.ply").points, fused.points)
    assert client.get(f"/jobs/{job_id}/cloud", params={"max_points": 0}).status_code == 422


def test_cameras_match_the_stored_camera_files(client: TestClient, gt_job, tmp_path: Path) -> None:
    job_id, _ = gt_job
    items = client.get(f"/jobs/{job_id}/cameras").json()["items"]
    assert [c["view_id"] for c in items] == [0, 1, 2]
    for cam in items:
        text = client.get(f"/jobs/{job_id}/artifacts/cams/{cam['view_id']:08d}_cam.txt").content
        (tmp_path / "cam.txt").write_bytes(text)
        stored = read_cam(tmp_path / "cam.txt")
        assert np.allclose(cam["K"], stored.K) and np.allclose(cam["cam_T_world"], stored.cam_T_world)
        depth = np.load(io.BytesIO(client.get(f"/jobs/{job_id}/depth/{cam['view_id']}?format=npy").content))
        assert (cam["height"], cam["width"]) == depth.shape


def test_error_map_is_the_distance_to_the_ground_truth(client: TestClient, gt_job) -> None:
    job_id, _ = gt_job
    depth = np.load(io.BytesIO(client.get(f"/jobs/{job_id}/depth/1?format=npy").content))
    error = np.load(io.BytesIO(client.get(f"/jobs/{job_id}/error/1?format=npy").content))
    assert error.shape == depth.shape
    valid = np.isfinite(depth) & (depth > 0)
    assert np.array_equal(np.isfinite(error), valid)
    assert np.allclose(error[valid], np.maximum(np.abs(depth[valid] - GT_DEPTH), 1e-9), rtol=1e-5)
    png = client.get(f"/jobs/{job_id}/error/1?format=png")
    assert png.headers["content-type"] == "image/png"
    assert float(png.headers["x-value-max"]) == pytest.approx(float(error[valid].max()), rel=1e-6)


def test_error_map_without_ground_truth_is_404(client: TestClient, scene_zip: bytes, run_queued) -> None:
    job_id = upload(client, scene_zip, PARAMS).json()["id"]
    run_queued()
    response = client.get(f"/jobs/{job_id}/error/0")
    assert response.status_code == 404 and "ground-truth" in response.json()["detail"]
    assert client.get(f"/jobs/{job_id}/cloud", params={"source": "gt"}).status_code == 404


def test_decimate_keeps_grey_for_clouds_without_colours(tmp_path: Path) -> None:
    path = tmp_path / "plain.ply"
    points = np.arange(30, dtype=np.float32).reshape(10, 3)
    header = "ply\nformat binary_little_endian 1.0\nelement vertex 10\n"
    header += "property float x\nproperty float y\nproperty float z\nend_header\n"
    path.write_bytes(header.encode() + points.tobytes())
    result = decimate_cloud(path.read_bytes(), 4, "test cloud")
    cloud = _ply(result.ply, tmp_path, "out.ply")
    assert (result.total, result.kept, len(cloud)) == (10, 4, 4)
    assert (cloud.colours == 160).all()


def test_decimate_names_a_bad_cloud() -> None:
    from service.errors import StorageError

    with pytest.raises(StorageError, match="the fused cloud of job x"):
        decimate_cloud(b"not a ply", 10, "the fused cloud of job x")


def _js_regexes(source: str, name: str) -> list[tuple[str, str, str]]:
    """(pattern, flags, rest of the entry) of each ``[/.../flags, ...]`` entry of ``const NAME = [...]``."""
    block = source.split(f"{name} = [", 1)[1].split("\n];", 1)[0]
    return [
        (m.group(1).replace("\\/", "/"), m.group(2), m.group(3).strip())
        for m in re.finditer(r"\[/(.+?)/([a-z]*), (.+)\],?$", block, re.MULTILINE)
    ]


def test_browser_checks_use_the_servers_rules() -> None:
    """The dashboard's checks before an upload (service/web/src/scene.js) name the files the server's
    upload checks accept, skip the same archive junk and test the same leading bytes."""
    from service.uploads import ARCHIVE_JUNK, MAGIC, SCENE_PATTERNS

    source = (Path(__file__).resolve().parents[2] / "service" / "web" / "src" / "scene.js").read_text()
    names = _js_regexes(source, "SCENE_NAMES")
    assert [(p, "i" in f, label.strip('"')) for p, f, label in names] == [
        (pattern.pattern, bool(pattern.flags & re.IGNORECASE), label) for pattern, label in SCENE_PATTERNS
    ]
    junk = source.split("const JUNK = /", 1)[1].split("/;", 1)[0].replace("\\/", "/")
    assert junk == ARCHIVE_JUNK.pattern
    magic = _js_regexes(source, "MAGIC")
    assert len(magic) == len(MAGIC)
    for (pattern, flags, rest), (server_pattern, magics, what) in zip(magic, MAGIC, strict=True):
        assert pattern == server_pattern.pattern and ("i" in flags) == bool(server_pattern.flags & re.IGNORECASE)
        groups = rest.split("]], ")[0].strip("[]").split("], [")
        arrays = [bytes(int(b, 16) for b in group.split(", ")) for group in groups]
        assert tuple(arrays) == magics and rest.endswith(f'"{what}"')
