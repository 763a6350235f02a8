"""Binary PLY writing and reading, and compatibility with open3d."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from mvs.errors import ShapeError
from mvs.io.ply import PLYError, read_ply, write_ply


@pytest.fixture
def cloud():
    rng = np.random.default_rng(3)
    points = rng.normal(size=(50, 3)).astype(np.float32)
    colours = rng.integers(0, 256, size=(50, 3), dtype=np.uint8)
    normals = rng.normal(size=(50, 3)).astype(np.float32)
    return points, colours, normals


def test_round_trip(cloud, tmp_path):
    points, colours, normals = cloud
    write_ply(tmp_path / "a.ply", points, colours)
    back = read_ply(tmp_path / "a.ply")
    assert np.array_equal(back.points, points) and np.array_equal(back.colours, colours)
    assert back.normals is None and len(back) == 50
    write_ply(tmp_path / "b.ply", points, colours, normals)
    back = read_ply(tmp_path / "b.ply")
    assert np.array_equal(back.normals, normals) and np.array_equal(back.colours, colours)


def test_header_is_binary_little_endian_with_standard_names(cloud, tmp_path):
    points, colours, _ = cloud
    write_ply(tmp_path / "a.ply", points, colours)
    data = (tmp_path / "a.ply").read_bytes()
    header = data[: data.index(b"end_header\n") + len(b"end_header\n")].decode()
    assert "format binary_little_endian 1.0" in header and "element vertex 50" in header
    for line in ("property float x", "property float z", "property uchar red", "property uchar blue"):
        assert line in header
    assert len(data) == len(header) + 50 * (3 * 4 + 3)
    assert not list(tmp_path.glob("*.tmp"))


def test_open3d_reads_what_we_write(cloud, tmp_path):
    points, colours, normals = cloud
    write_ply(tmp_path / "a.ply", points, colours, normals)
    pcd = o3d.io.read_point_cloud(str(tmp_path / "a.ply"))
    assert np.allclose(np.asarray(pcd.points), points)
    assert np.allclose(np.asarray(pcd.colors) * 255, colours, atol=1e-3)
    assert np.allclose(np.asarray(pcd.normals), normals, atol=1e-6)


def test_we_read_what_open3d_writes(cloud, tmp_path):
    points, colours, _ = cloud
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    pcd.colors = o3d.utility.Vector3dVector(colours / 255.0)
    for ascii_ in (False, True):
        path = tmp_path / f"o3d_{ascii_}.ply"
        o3d.io.write_point_cloud(str(path), pcd, write_ascii=ascii_)
        back = read_ply(path)
        assert np.allclose(back.points, points, atol=1e-5)
        assert np.array_equal(back.colours, colours)


def test_big_endian_short_names_float_colours_and_other_elements(tmp_path):
    rows = np.array(
        [(1.0, 2.0, 3.0, 0.5, 1.0, 0.0), (4.0, 5.0, 6.0, 0.0, 0.2, 1.0)],
        dtype=[("x", ">f8"), ("y", ">f8"), ("z", ">f8"), ("r", ">f4"), ("g", ">f4"), ("b", ">f4")],
    )
    camera = np.array([(7, 8)], dtype=[("a", ">i4"), ("b", ">i2")])
    header = (
        "ply\nformat binary_big_endian 1.0\ncomment test\nelement camera 1\nproperty int a\nproperty short b\n"
        "element vertex 2\nproperty double x\nproperty double y\nproperty double z\n"
        "property float r\nproperty float g\nproperty float b\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
    )
    (tmp_path / "be.ply").write_bytes(header.encode() + camera.tobytes() + rows.tobytes() + b"\x03" + bytes(12))
    back = read_ply(tmp_path / "be.ply")
    assert back.points.tolist() == [[1, 2, 3], [4, 5, 6]]
    assert back.colours.tolist() == [[128, 255, 0], [0, 51, 255]]


def test_ascii_without_colours(tmp_path):
    (tmp_path / "a.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
        "property float quality\nend_header\n0 0 0 1\n1.5 2 -3 0.5\n"
    )
    back = read_ply(tmp_path / "a.ply")
    assert back.points.tolist() == [[0, 0, 0], [1.5, 2, -3]] and back.colours is None


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"obj\n", "1: not a PLY file"),
        (b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\n", "no 'end_header'"),
        (b"ply\nformat weird 1.0\nend_header\n", "2: unknown format line"),
        (b"ply\nelement vertex 1\nproperty float x\nend_header\n", "no 'format' line"),
        (b"ply\nformat ascii 1.0\nelement face 1\nproperty float a\nend_header\n1\n", "no 'vertex' element"),
        (
            b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n",
            "3: the vertex element needs scalar properties x, y, z",
        ),
        (
            b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
            b"property float z\nend_header\n" + bytes(12),
            "truncated vertex data (1 of 2 vertices)",
        ),
        (
            b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
            b"property float z\nend_header\n1 2 3\n4 5\n",
            "9: vertex 1 has 2 values, expected 3",
        ),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
            b"property float z\nend_header\n1 2 q\n",
            "not all numbers",
        ),
        (
            b"ply\nformat binary_little_endian 1.0\nelement face 1\nproperty list uchar int v\n"
            b"element vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n",
            "3: element 'face' with list properties comes before the vertices",
        ),
    ],
)
def test_malformed_files_name_the_file_line_and_problem(tmp_path, content, message):
    path = tmp_path / "bad.ply"
    path.write_bytes(content)
    with pytest.raises(PLYError) as info:
        read_ply(path)
    assert str(path) in str(info.value) and message in str(info.value)


def test_missing_file_and_bad_arrays(tmp_path, cloud):
    points, colours, _ = cloud
    with pytest.raises(PLYError, match="cannot open"):
        read_ply(tmp_path / "nope.ply")
    with pytest.raises(ShapeError, match="colours"):
        write_ply(tmp_path / "a.ply", points, colours[:10])
    with pytest.raises(PLYError, match="uint8"):
        write_ply(tmp_path / "a.ply", points, colours.astype(np.float32))


def test_empty_cloud(tmp_path):
    write_ply(tmp_path / "e.ply", np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8))
    assert len(read_ply(tmp_path / "e.ply")) == 0
