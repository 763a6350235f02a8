"""The bad-input table: every refusal gets the right 4xx, a problem-details body whose detail
names what is wrong, and leaves nothing behind: no object in the storage, no scratch file, no
file outside the job's folders, no job row."""

from __future__ import annotations

import io
import json
import os
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from svc_helpers import LOCAL_CLIENT, scene_dir, scene_files, tar_bytes, upload, zip_bytes

from api_schemas.problems import PROBLEM_MEDIA_TYPE
from service.api.app import create_app
from service.context import Services

PNG = b"\x89PNG\r\n\x1a\n"
MIB = 1024 * 1024


def _scene(tmp: Path, **kwargs: object) -> dict[str, bytes]:
    return scene_files(scene_dir(tmp / "s", **kwargs))


def _corrupt_zip(tmp: Path) -> bytes:
    data = bytearray(zip_bytes(_scene(tmp)))
    middle = len(data) // 2
    data[middle : middle + 64] = b"\x00" * 64  # damages a member's compressed data (CRC fails)
    return bytes(data)


def _bomb(count: int, size: int) -> dict[str, bytes]:
    """Zero-filled members: they compress about 1000 times."""
    return {f"images/{i:08d}.png": PNG + bytes(size - len(PNG)) for i in range(count)}


def _dense_bomb(count: int, size: int) -> dict[str, bytes]:
    """Members of random bits (one bit per byte): they compress about 7 times, under the ratio
    limit, so only the total of unpacked bytes stops them."""
    rng = np.random.default_rng(0)
    return {
        f"images/{i:08d}.png": PNG + rng.integers(0, 2, size - len(PNG), dtype=np.uint8).tobytes() for i in range(count)
    }


CASES: list[tuple[str, Callable[[Path], bytes], int, str]] = [
    ("not an archive", lambda t: b"this is not an archive at all", 422, "not a zip or tar archive"),
    ("corrupt zip", _corrupt_zip, 422, "archive is corrupt"),
    ("truncated tar.gz", lambda t: tar_bytes(_scene(t))[:-200], 422, "archive is corrupt"),
    ("zip with ../", lambda t: zip_bytes(_scene(t) | {"../evil.txt": b"x"}), 422, "'..' is not allowed"),
    ("zip with nested ../", lambda t: zip_bytes({"images/../../evil.png": PNG}), 422, "'..' is not allowed"),
    ("tar with absolute path", lambda t: tar_bytes(_scene(t) | {"/tmp/evil.txt": b"x"}), 422, "absolute paths"),
    ("zip with absolute path", lambda t: zip_bytes({"/etc/evil.txt": b"x"}), 422, "absolute paths"),
    ("windows drive path", lambda t: tar_bytes({"C:/evil.txt": b"x"}), 422, "absolute paths"),
    ("backslash path", lambda t: zip_bytes({"images\\00000000.png": PNG}), 422, "backslashes"),
    (
        "zip with a symlink",
        lambda t: zip_bytes(_scene(t), symlinks={"pair.txt.lnk": "/etc/passwd"}),
        422,
        "symbolic links",
    ),
    (
        "tar with a symlink",
        lambda t: tar_bytes(_scene(t), symlinks={"images/00000009.png": "/etc/passwd"}),
        422,
        "links are not allowed",
    ),
    ("zip bomb, one member", lambda t: zip_bytes(_bomb(1, 2 * MIB)), 413, "limit of 1048576 bytes for one file"),
    ("zip bomb, many members", lambda t: zip_bytes(_dense_bomb(5, MIB - 1)), 413, "expands past 4194304 bytes"),
    ("tar.gz bomb", lambda t: tar_bytes(_dense_bomb(5, MIB - 1)), 413, "expands past 4194304 bytes"),
    ("zip of zeros", lambda t: zip_bytes(_bomb(3, MIB - 1)), 413, "more than 100 times (the compression ratio"),
    ("tar.gz of zeros", lambda t: tar_bytes(_bomb(3, MIB - 1)), 413, "times its size (the compression ratio limit)"),
    (
        "too many files",
        lambda t: zip_bytes({f"gt_depths/{i:08d}.pfm": b"Pf\n" for i in range(51)}),
        422,
        "more than 50 entries",
    ),
    ("empty archive", lambda t: zip_bytes({}), 422, "holds no files"),
    (
        "missing cameras",
        lambda t: zip_bytes({k: v for k, v in _scene(t).items() if k != "cams/00000001_cam.txt"}),
        422,
        "images/00000001.png: image has no camera file cams/00000001_cam.txt",
    ),
    (
        "wrong pair ids",
        lambda t: zip_bytes(_scene(t) | {"pair.txt": b"3\n0\n1 7 1.0\n1\n1 0 1.0\n2\n1 0 1.0\n"}),
        422,
        "pair.txt:3: source view(s) 7 of view 0 are not views of the scene",
    ),
    (
        "bad camera",
        lambda t: zip_bytes(_scene(t) | {"cams/00000000_cam.txt": b"extrinsic\n1 0 0\n"}),
        422,
        "cams/00000000_cam.txt",
    ),
    (
        "text file named .png",
        lambda t: zip_bytes(_scene(t) | {"images/00000000.png": b"hello, I am text"}),
        422,
        "images/00000000.png: not a PNG image",
    ),
    (
        "unknown file",
        lambda t: zip_bytes(_scene(t) | {"notes/readme.txt": b"hi"}),
        422,
        "not a file of an MVSNet scene",
    ),
    (
        "photo name beside cameras",
        lambda t: zip_bytes(_scene(t) | {"images/IMG_0001.png": PNG}),
        422,
        "images/IMG_0001.png: a scene with cameras (cams/, pair.txt) names its images by view id",
    ),
    ("too many views", lambda t: zip_bytes(_scene(t, views=9)), 422, "9 images, more than the limit of 8 views"),
    ("duplicate member", lambda t: _duplicate_zip(_scene(t)), 422, "appears twice"),
]


def _duplicate_zip(files: dict[str, bytes]) -> bytes:
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as archive:
        for name, data in files.items():
            archive.writestr(name, data)
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            archive.writestr("pair.txt", b"again")
    return out.getvalue()


def assert_problem(response, status: int, fragment: str) -> dict:
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == PROBLEM_MEDIA_TYPE
    body = response.json()
    assert body["status"] == status and body["type"].startswith("https://nr2.dev/problems/") and body["title"]
    assert fragment in body["detail"], body["detail"]
    return body


def assert_nothing_left(services: Services, tmp_path: Path) -> None:
    assert services.storage.list("") == [], "objects were stored for a refused upload"
    incoming = services.settings.resolved_work_dir / "incoming"
    assert not incoming.exists() or list(incoming.iterdir()) == []
    assert services.store.list("local", None, 10, 0)[1] == 0
    for evil in (tmp_path / "evil.txt", Path("/tmp/evil.txt"), Path("/etc/evil.txt"), tmp_path / "work" / "evil.txt"):
        assert not evil.exists(), f"{evil} was written"


@pytest.mark.parametrize(("name", "archive", "status", "fragment"), CASES, ids=[c[0] for c in CASES])
def test_bad_archive(
    client: TestClient, services: Services, tmp_path: Path, name: str, archive, status: int, fragment: str
) -> None:
    data = archive(tmp_path)
    assert_problem(upload(client, data, {"num_depth": 16}), status, fragment)
    assert_nothing_left(services, tmp_path)


BAD_PARAMS = [
    ('{"num_depth": 16', "not valid JSON"),
    ("[1, 2]", "must be a JSON object"),
    ('{"num_depth": 3}', "params.num_depth: Input should be greater than or equal to 8"),
    ('{"num_dpeth": 16}', "params.num_dpeth: Extra inputs are not permitted"),
    ('{"fusion": "magic"}', "params.fusion: Input should be 'nr2', 'd2hc' or 'fixed'"),
    ('{"views": [1, 1, 2]}', "view ids must be unique"),
    ('{"views": [4]}', "params.views: List should have at least 2 items"),
    ('{"max_dim": "big"}', "params.max_dim: Input should be a valid integer"),
]


@pytest.mark.parametrize(("params", "fragment"), BAD_PARAMS, ids=[p for p, _ in BAD_PARAMS])
def test_malformed_parameters(
    client: TestClient, services: Services, scene_zip: bytes, tmp_path: Path, params: str, fragment: str
) -> None:
    response = client.post("/jobs", files={"scene": ("s.zip", scene_zip)}, data={"params": params})
    body = assert_problem(response, 422, fragment)
    if "params." in fragment:
        assert body["errors"][0]["loc"][0] == "params"
    assert_nothing_left(services, tmp_path)


def test_views_not_in_the_scene(client: TestClient, services: Services, scene_zip: bytes, tmp_path: Path) -> None:
    response = upload(client, scene_zip, {"views": [0, 7]})
    assert_problem(response, 422, "requested view(s) 7 are not in the scene")
    assert_nothing_left(services, tmp_path)


def test_malformed_requests(client: TestClient, services: Services, tmp_path: Path) -> None:
    assert_problem(
        client.post("/jobs", content=b"{", headers={"content-type": "application/json"}), 422, "not valid JSON"
    )
    assert_problem(client.post("/jobs", json={"parms": {}}), 422, "unknown fields ['parms']")
    assert_problem(client.post("/jobs", json={"params": {"num_src": 0}}), 422, "params.num_src")
    assert_problem(
        client.post("/jobs", content=b"x", headers={"content-type": "text/plain"}), 422, "unsupported content type"
    )
    assert_problem(
        client.post("/jobs", content=b"--x\r\n", headers={"content-type": "multipart/form-data"}),
        422,
        "with a boundary",
    )
    form = client.post("/jobs", files={"other": ("a", b"b")})
    assert_problem(form, 422, "unexpected form field 'other'")
    assert_problem(client.get("/jobs", params={"limit": 0}), 422, "query.limit")
    assert_problem(client.post("/jobs", json={}, headers={"Idempotency-Key": "x" * 300}), 422, "Idempotency-Key")
    assert_nothing_left(services, tmp_path)


def test_oversized_requests(client: TestClient, services: Services, tmp_path: Path) -> None:
    limit = services.settings.max_archive_request_bytes
    big = b"0" * (limit + 1)
    declared = client.post("/jobs", content=big, headers={"content-type": "multipart/form-data; boundary=x"})
    assert_problem(declared, 413, f"larger than the limit of {limit}")

    def chunks():  # no Content-Length: refused while the bytes arrive
        for _ in range(limit // (256 * 1024) + 2):
            yield b"0" * (256 * 1024)

    streamed = client.post("/jobs", content=chunks(), headers={"content-type": "multipart/form-data; boundary=x"})
    assert_problem(streamed, 413, "larger than the limit")
    small = client.post(
        "/jobs", content=b"{" * (services.settings.max_request_bytes + 1), headers={"content-type": "application/json"}
    )
    assert_problem(small, 413, "larger than the limit")
    archive = client.post("/jobs", files={"scene": ("s.zip", b"\0" * (services.settings.max_upload_bytes + 10))})
    assert_problem(archive, 413, "larger than")
    assert_nothing_left(services, tmp_path)


def test_bad_file_uploads(client: TestClient, services: Services, tmp_path: Path) -> None:
    job_id = client.post("/jobs", json={}).json()["id"]
    assert_problem(client.put(f"/jobs/{job_id}/files/%2E%2E/%2E%2E/evil.txt", content=b"x"), 422, "'..' is not allowed")
    assert_problem(client.put(f"/jobs/{job_id}/files/%2Fetc%2Fevil.txt", content=b"x"), 422, "absolute paths")
    assert_problem(
        client.put(f"/jobs/{job_id}/files/images/00000000.jpg", content=b"GIF89a..."), 422, "not a JPEG image"
    )
    assert_problem(
        client.put(f"/jobs/{job_id}/files/images/cat.gif", content=b"GIF89a"),
        422,
        "not a file of an MVSNet scene",
    )
    too_big = client.put(
        f"/jobs/{job_id}/files/gt_points.ply", content=b"ply" + b"0" * services.settings.max_file_bytes
    )
    assert_problem(too_big, 413, "larger than the limit")
    assert_problem(client.post(f"/jobs/{job_id}/commit"), 422, "has no files")
    assert services.storage.list("") == []
    assert not (tmp_path / "evil.txt").exists()


def test_commit_of_a_bad_scene_keeps_the_job_uploading(client: TestClient, scene: Path) -> None:
    job_id = client.post("/jobs", json={}).json()["id"]
    files = scene_files(scene)
    for path, data in files.items():
        if path != "cams/00000002_cam.txt":
            client.put(f"/jobs/{job_id}/files/{path}", content=data)
    assert_problem(client.post(f"/jobs/{job_id}/commit"), 422, "images/00000002.png: image has no camera file")
    assert client.get(f"/jobs/{job_id}").json()["status"] == "uploading"
    client.put(f"/jobs/{job_id}/files/cams/00000002_cam.txt", content=files["cams/00000002_cam.txt"])
    assert client.post(f"/jobs/{job_id}/commit").json()["status"] == "queued"


UNKNOWN = "0123456789abcdef0123456789abcdef"
JOB_ROUTES = [
    ("GET", "/jobs/{id}"),
    ("POST", "/jobs/{id}/cancel"),
    ("POST", "/jobs/{id}/commit"),
    ("DELETE", "/jobs/{id}"),
    ("PUT", "/jobs/{id}/files/pair.txt"),
    ("GET", "/jobs/{id}/files"),
    ("GET", "/jobs/{id}/pointcloud"),
    ("GET", "/jobs/{id}/depth/0"),
    ("GET", "/jobs/{id}/confidence/0"),
    ("GET", "/jobs/{id}/metrics"),
    ("GET", "/jobs/{id}/artifacts"),
    ("GET", "/jobs/{id}/artifacts/points.ply"),
    ("GET", "/jobs/{id}/log"),
    ("GET", "/jobs/{id}/events"),
]


@pytest.mark.parametrize(("method", "route"), JOB_ROUTES)
def test_unknown_job_is_404_everywhere(client: TestClient, method: str, route: str) -> None:
    response = client.request(method, route.format(id=UNKNOWN), content=b"3\n" if method == "PUT" else None)
    assert_problem(response, 404, f"job {UNKNOWN} not found")


@pytest.mark.parametrize(("method", "route"), JOB_ROUTES)
def test_another_keys_job_is_404_everywhere(services: Services, scene_zip: bytes, method: str, route: str) -> None:
    _, alice = services.keys.create("alice")
    _, bob = services.keys.create("bob")
    app = create_app(services=services, maintenance=False)
    with TestClient(app, client=LOCAL_CLIENT) as client:
        job_id = upload(client, scene_zip, {"num_depth": 16}, {"X-API-Key": alice}).json()["id"]
        response = client.request(
            method, route.format(id=job_id), headers={"X-API-Key": bob}, content=b"3\n" if method == "PUT" else None
        )
        assert_problem(response, 404, f"job {job_id} not found")
        assert client.get(f"/jobs/{job_id}", headers={"X-API-Key": alice}).status_code == 200


def test_unknown_route_and_method(client: TestClient) -> None:
    assert_problem(client.get("/nope"), 404, "no route GET /nope")
    assert client.patch("/jobs").status_code == 405
    assert client.patch("/jobs").headers["content-type"] == PROBLEM_MEDIA_TYPE
    assert_problem(client.get(f"/jobs/{UNKNOWN}/depth/-1"), 422, "view_id")
    assert_problem(client.get(f"/jobs/{UNKNOWN}/depth/0", params={"format": "tiff"}), 422, "format")


def test_detail_is_json_for_machines(client: TestClient) -> None:
    body = client.get(f"/jobs/{UNKNOWN}").json()
    assert json.loads(json.dumps(body))["instance"] == f"/jobs/{UNKNOWN}"
    assert os.sep not in body["detail"] or "/" in body["detail"]
