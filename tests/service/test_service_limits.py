"""The limits of a service that faces the internet, each sent its hostile input (issue 11): files
for views the scene lacks, pixel bombs, lying PFM headers, images that do not fit their cameras,
archives of folders, uploads per key, numbers past what a database column holds, params JSON that
breaks the parser, a refused PUT racing a commit, and the input of canceled jobs."""

from __future__ import annotations

import io
import json
import struct
import zlib
from datetime import timedelta
from pathlib import Path

import anyio
import pytest
from fastapi.testclient import TestClient
from PIL import Image
from svc_helpers import scene_dir, scene_files, tar_bytes, upload, zip_bytes
from test_service_bad_input import assert_nothing_left, assert_problem

from api_schemas.jobs import JobStatus
from service import jobs
from service.context import Services
from service.errors import Conflict
from service.reconcile import cleanup
from service.storage import input_key, input_prefix
from service.store.jobstore import FileEntry, utcnow
from service.uploads import UploadLimits, extract_archive


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png_claiming(width: int, height: int) -> bytes:
    """A small, well-formed PNG whose header says ``width`` x ``height`` (its pixel data is one
    compressed row: decoding it would need the whole frame, reading its header does not)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + _chunk(b"IHDR", ihdr)
        + _chunk(b"IDAT", zlib.compress(bytes(width + 1)))
        + _chunk(b"IEND", b"")
    )


def _scene(tmp: Path, **kwargs: object) -> dict[str, bytes]:
    return scene_files(scene_dir(tmp / "s", **kwargs))


def test_files_for_views_the_scene_lacks_are_refused(client: TestClient, services: Services, tmp_path: Path) -> None:
    files = _scene(tmp_path) | {f"gt_depths/{i:08d}.pfm": b"Pf\n1 1\n-1\n" + bytes(4) for i in (10, 11, 12, 13)}
    body = assert_problem(upload(client, zip_bytes(files)), 422, "gt_depths/00000010.pfm, gt_depths/00000011.pfm")
    assert "views the scene has no image of" in body["detail"]
    assert_nothing_left(services, tmp_path)


def test_pixel_bomb_is_refused_from_its_header(client: TestClient, services: Services, tmp_path: Path) -> None:
    for side in (13000, 30000):  # 30000x30000 is past the size Pillow refuses to open at all
        bomb = png_claiming(side, side)
        assert len(bomb) < 64 * 1024
        files = _scene(tmp_path) | {"images/00000001.png": bomb}
        body = assert_problem(upload(client, zip_bytes(files)), 413, f"images/00000001.png: {side}x{side} pixels")
        assert f"limit of {services.settings.max_image_pixels} pixels" in body["detail"]
    assert_nothing_left(services, tmp_path)


def test_a_lying_ground_truth_header_is_refused(client: TestClient, services: Services, tmp_path: Path) -> None:
    lying = b"Pf\n99999 99999\n-1.0\n" + bytes(20)
    assert len(lying) == 40
    files = _scene(tmp_path) | {"gt_depths/00000000.pfm": lying}
    assert_problem(upload(client, zip_bytes(files)), 422, "gt_depths/00000000.pfm: its header says 99999x99999 pixels")
    files["gt_depths/00000000.pfm"] = b"PF\n2 2\n-1.0\n" + bytes(48)
    assert_problem(upload(client, zip_bytes(files)), 422, "one-channel PFM")
    assert_nothing_left(services, tmp_path)


def test_an_image_smaller_than_its_camera_is_refused(client: TestClient, services: Services, tmp_path: Path) -> None:
    files = _scene(tmp_path, size=(160, 128))
    small = Image.open(io.BytesIO(files["images/00000001.png"])).resize((80, 64))
    out = io.BytesIO()
    small.save(out, format="PNG")
    files["images/00000001.png"] = out.getvalue()
    body = assert_problem(upload(client, zip_bytes(files)), 422, "view 1: images/00000001.png is 80x64")
    assert "fits an image of about 160x128" in body["detail"]
    assert (
        "resize the image to 160x128, or multiply the first two rows of its intrinsic matrix by 0.5" in body["detail"]
    )
    assert_nothing_left(services, tmp_path)


def test_folders_count_against_the_entry_limit(client: TestClient, services: Services, tmp_path: Path) -> None:
    import tarfile

    out = io.BytesIO()
    with tarfile.open(fileobj=out, mode="w:gz") as archive:
        for i in range(services.settings.max_files + 1):
            info = tarfile.TarInfo(f"d{i}")
            info.type = tarfile.DIRTYPE
            archive.addfile(info)
        for name, data in _scene(tmp_path).items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            archive.addfile(info, io.BytesIO(data))
    body = assert_problem(upload(client, out.getvalue(), filename="s.tar.gz"), 422, "more than 50 entries")
    assert "files and folders count alike" in body["detail"]
    assert_nothing_left(services, tmp_path)


def test_a_scene_inside_one_folder_is_still_accepted(client: TestClient, tmp_path: Path) -> None:
    files = _scene(tmp_path)
    for make in (zip_bytes, tar_bytes):
        response = upload(client, make({f"scan1/{k}": v for k, v in files.items()}), {"num_depth": 16})
        assert response.status_code == 202, response.text
        assert response.json()["input"]["files"] == len(files)


def test_extraction_reads_a_tar_stream_once(tmp_path: Path) -> None:
    """The archive is read as one stream: a pipe, which cannot be read twice, extracts completely."""
    import os
    import threading

    data = tar_bytes(_scene(tmp_path))
    fifo = tmp_path / "pipe.tar.gz"
    os.mkfifo(fifo)
    writer = threading.Thread(target=lambda: fifo.write_bytes(data))
    writer.start()
    limits = UploadLimits(max_upload_bytes=1 << 30, max_file_bytes=1 << 28, max_files=100)
    entries = extract_archive(fifo, tmp_path / "out", limits)
    writer.join(timeout=60)
    assert sorted(e.path for e in entries) == sorted(_scene(tmp_path))


def test_uploads_per_key_are_bounded(client: TestClient, services: Services, scene_zip: bytes) -> None:
    limit = services.upload_slots.per_owner
    job_id = client.post("/jobs", json={}).json()["id"]
    slots = [services.upload_slots.hold("local") for _ in range(limit)]
    for slot in slots:
        slot.__enter__()
    try:
        refused = upload(client, scene_zip, {"num_depth": 16})
        body = assert_problem(refused, 429, f"already has {limit} uploads in flight, the limit is {limit}")
        assert refused.headers["retry-after"] == "5"
        assert_problem(client.put(f"/jobs/{job_id}/files/pair.txt", content=b"1\n"), 429, "uploads in flight")
        assert services.upload_slots.in_flight("other-key") == 0
        assert body["title"] == "Too many requests"
    finally:
        for slot in slots:
            slot.__exit__(None, None, None)
    assert services.upload_slots.in_flight("local") == 0
    assert upload(client, scene_zip, {"num_depth": 16}).status_code == 202


@pytest.mark.parametrize(
    ("url", "fragment"),
    [
        ("/jobs?offset=9223372036854775808", "query.offset"),
        ("/jobs?offset=-1", "query.offset"),
        ("/jobs/0123456789abcdef0123456789abcdef/log?since=9223372036854775808", "query.since"),
        ("/jobs/0123456789abcdef0123456789abcdef/depth/99999999999999999999", "path.view_id"),
    ],
)
def test_numbers_past_a_database_integer_are_422(client: TestClient, url: str, fragment: str) -> None:
    assert_problem(client.get(url), 422, fragment)


def test_a_huge_last_event_id_starts_the_stream_over(client: TestClient, scene_zip: bytes) -> None:
    job_id = upload(client, scene_zip, {"num_depth": 16}).json()["id"]
    client.post(f"/jobs/{job_id}/cancel")
    with client.stream("GET", f"/jobs/{job_id}/events", headers={"Last-Event-ID": f"{2**63}:{2**64}"}) as stream:
        assert stream.status_code == 200
        text = "".join(stream.iter_text())
    assert "event: end" in text and "committed" in text


HOSTILE_PARAMS = [
    ("[" * 10000, "nested too deeply"),
    ('{"max_dim": ' + "9" * 5000 + "}", "holds a number of more than 4300 digits; no job parameter takes that"),
    ('{"max_dim": "' + "9" * 5000 + '"}', "params.max_dim"),
    ('{"a": ' * 5000 + "1" + "}" * 5000, "nested too deeply"),
]


@pytest.mark.parametrize(
    ("params", "fragment"), HOSTILE_PARAMS, ids=["10000 [", "5000 digits", "5000-digit string", "5000 {"]
)
def test_params_that_break_a_json_parser_are_422(
    client: TestClient, services: Services, scene_zip: bytes, tmp_path: Path, params: str, fragment: str
) -> None:
    assert_problem(client.post("/jobs", files={"scene": ("s.zip", scene_zip)}, data={"params": params}), 422, fragment)
    body = params if params.startswith("[") else '{"params": ' + params + "}"
    assert_problem(client.post("/jobs", content=body, headers={"content-type": "application/json"}), 422, fragment)
    assert_nothing_left(services, tmp_path)


def _uploading_job(client: TestClient, files: dict[str, bytes]) -> str:
    job_id = client.post("/jobs", json={"params": {"num_depth": 16}}).json()["id"]
    for path, data in files.items():
        assert client.put(f"/jobs/{job_id}/files/{path}", content=data).status_code == 201
    return job_id


def test_a_put_refused_during_commit_changes_nothing(client: TestClient, services: Services, scene: Path) -> None:
    """The PUT passed its first status check, then the commit won; the PUT's bytes must not land."""
    files = scene_files(scene)
    job_id = _uploading_job(client, files)
    committed = []

    async def body():
        yield b"3\n0\n"
        committed.append(await anyio.to_thread.run_sync(jobs.commit_job, services, "local", job_id))
        yield b"garbage that is not a pair file\n"

    async def race() -> None:
        await jobs.put_file(services, "local", job_id, "pair.txt", body(), None)

    with pytest.raises(Conflict, match="files can only be added while it is uploading"):
        anyio.run(race)
    assert committed[0].status == JobStatus.queued
    stored = services.storage.get_bytes(input_key(job_id, "pair.txt"))
    assert stored == files["pair.txt"]
    record = {f.path: f.sha256 for f in services.store.files(job_id)}
    assert (
        record["pair.txt"]
        == FileEntry("pair.txt", len(stored), __import__("hashlib").sha256(stored).hexdigest()).sha256
    )
    assert not [k for k in services.storage.list(f"jobs/{job_id}/") if "/pending/" in k]


def test_a_commit_that_raced_a_put_is_refused(client: TestClient, services: Services, scene: Path) -> None:
    files = scene_files(scene)
    job_id = _uploading_job(client, files)
    checked = [FileEntry(f.path, f.size, f.sha256) for f in services.store.files(job_id)]
    assert client.put(f"/jobs/{job_id}/files/pair.txt", content=files["pair.txt"] + b"\n").status_code == 200
    with pytest.raises(Conflict, match="its files changed while the commit checked them; commit again"):
        services.store.commit(job_id, "local", views_total=3, input_views=3, expected_files=checked)
    assert client.get(f"/jobs/{job_id}").json()["status"] == "uploading"
    assert client.post(f"/jobs/{job_id}/commit").json()["status"] == "queued"


def test_a_canceled_jobs_input_is_freed(client: TestClient, services: Services, scene_zip: bytes) -> None:
    job_id = upload(client, scene_zip, {"num_depth": 16}).json()["id"]
    kept = upload(client, scene_zip, {"num_depth": 24}).json()["id"]
    assert client.post(f"/jobs/{job_id}/cancel").json()["status"] == "canceled"
    assert services.storage.list(input_prefix(job_id))
    soon = cleanup(services, now=utcnow())
    assert job_id not in soon.freed_inputs and services.storage.list(input_prefix(job_id))
    later = utcnow() + timedelta(seconds=services.settings.input_retention_seconds + 1)
    report = cleanup(services, now=later)
    assert report.freed_inputs == [job_id]
    assert services.storage.list(input_prefix(job_id)) == []
    assert services.storage.list(input_prefix(kept)), "a queued job's input was freed"
    view = client.get(f"/jobs/{job_id}").json()
    assert view["status"] == "canceled" and view["expires_at"] is not None
    assert json.loads(json.dumps(client.get(f"/jobs/{job_id}/log").json()))["lines"]


@pytest.mark.parametrize("fmt", ["PNG", "JPEG"])
@pytest.mark.parametrize("mode", ["L", "RGB"])
def test_header_size_agrees_with_pillow(tmp_path: Path, fmt: str, mode: str) -> None:
    from service.scene_checks import header_size

    path = tmp_path / f"x.{fmt.lower()}"
    Image.new(mode, (37, 21)).save(path, format=fmt, **({"progressive": True} if fmt == "JPEG" else {}))
    assert header_size(path) == (37, 21)
    path.write_bytes(b"\xff\xd8\xff\xe0\x00\x10" + bytes(14))
    with pytest.raises(ValueError, match="no frame header"):
        header_size(path)
