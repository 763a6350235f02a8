"""COLMAP sparse models, text (``*.txt``) and binary (``*.bin``), read into calibrated images and points.

Convention (COLMAP):
    - ``images``: ``qvec = (w, x, y, z)`` is the unit quaternion of the world -> camera rotation R and
      ``tvec`` its translation t, so x_cam = R X + t, i.e. ``cam_T_world = [R t; 0 0 0 1]``.
    - Pixel coordinates start at the top-left corner of the top-left pixel (its centre is (0.5, 0.5)).
      The engine puts that centre at (0, 0) (:mod:`mvs.geometry`), so the imported principal point is
      COLMAP's minus 0.5 on both axes (:func:`intrinsics` returns COLMAP's K; :func:`calibrated_images`
      converts).
    - Only pinhole projections are usable: ``SIMPLE_PINHOLE``, ``PINHOLE``, and the radial/OpenCV
      models when their distortion moves no pixel by more than :data:`MAX_DISTORTION_PX`. Anything
      else must be undistorted first (``colmap image_undistorter``).

Files, per model folder: ``cameras``, ``images`` and ``points3D``, each ``.txt`` or ``.bin``.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvs.errors import CameraError, SceneError
from mvs.importers.calibrated_image import CalibratedImage, check_image_size, rigid_transform
from mvs.importers.scene_writer import ImportOptions, ImportResult, SceneGeometry, write_imported_scene

MAX_DISTORTION_PX = 0.1
"""Largest pixel displacement (over the image border) a distortion model may cause to be accepted."""

UNDISTORT_HINT = (
    "nr2 needs undistorted images with a pinhole camera: run `colmap image_undistorter --image_path IMAGES "
    "--input_path SPARSE --output_path DENSE` and import DENSE (its images/ and sparse/)"
)

# model id -> (name, parameter names), as in COLMAP's camera model list.
CAMERA_MODELS: dict[int, tuple[str, tuple[str, ...]]] = {
    0: ("SIMPLE_PINHOLE", ("f", "cx", "cy")),
    1: ("PINHOLE", ("fx", "fy", "cx", "cy")),
    2: ("SIMPLE_RADIAL", ("f", "cx", "cy", "k")),
    3: ("RADIAL", ("f", "cx", "cy", "k1", "k2")),
    4: ("OPENCV", ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")),
    5: ("OPENCV_FISHEYE", ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")),
    6: ("FULL_OPENCV", ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")),
    7: ("FOV", ("fx", "fy", "cx", "cy", "omega")),
    8: ("SIMPLE_RADIAL_FISHEYE", ("f", "cx", "cy", "k")),
    9: ("RADIAL_FISHEYE", ("f", "cx", "cy", "k1", "k2")),
    10: ("THIN_PRISM_FISHEYE", ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "sx1", "sy1")),
    11: (
        "RAD_TAN_THIN_PRISM_FISHEYE",
        ("fx", "fy", "cx", "cy", "k0", "k1", "k2", "k3", "k4", "k5", "p0", "p1", "s0", "s1", "s2", "s3"),
    ),
}
MODEL_IDS = {name: model_id for model_id, (name, _) in CAMERA_MODELS.items()}
# Models whose projection is a pinhole once their distortion parameters are zero.
PINHOLE_FAMILY = {"SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV"}


@dataclass(frozen=True)
class ColmapCamera:
    """One entry of ``cameras``: a model name, the image size and the model's parameters."""

    camera_id: int
    model: str
    width: int
    height: int
    params: tuple[float, ...]


@dataclass(frozen=True)
class ColmapImage:
    """One registered image of ``images``.

    Attributes:
        qvec: (4,) unit quaternion (w, x, y, z) of the world -> camera rotation.
        tvec: (3,) world -> camera translation.
        xys: (M, 2) float64 keypoint positions in pixels.
        point3d_ids: (M,) int64 id of the 3D point each keypoint observes, -1 for none.
    """

    image_id: int
    qvec: np.ndarray
    tvec: np.ndarray
    camera_id: int
    name: str
    xys: np.ndarray
    point3d_ids: np.ndarray

    @property
    def cam_T_world(self) -> np.ndarray:
        """(4, 4) world -> camera."""
        return rigid_transform(rotation_from_qvec(self.qvec), self.tvec)


@dataclass(frozen=True)
class ColmapPoints:
    """The sparse points of ``points3D``, as arrays.

    Attributes:
        ids: (N,) int64 point ids.
        xyz: (N, 3) float64 world positions.
        rgb: (N, 3) uint8 colours.
        error: (N,) float64 mean reprojection errors in pixels.
        track_point: (T,) int64 row in ``ids`` of each track element.
        track_image: (T,) int64 image id of each track element.
    """

    ids: np.ndarray
    xyz: np.ndarray
    rgb: np.ndarray
    error: np.ndarray
    track_point: np.ndarray
    track_image: np.ndarray


@dataclass(frozen=True)
class ColmapModel:
    """A sparse model: cameras, registered images and 3D points, with the folder it came from."""

    path: Path
    cameras: dict[int, ColmapCamera]
    images: dict[int, ColmapImage]
    points: ColmapPoints


def rotation_from_qvec(qvec: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of a (4,) quaternion (w, x, y, z) (Hamilton convention, normalised first).

    Raises:
        CameraError: the quaternion is zero or not finite.
    """
    q = np.asarray(qvec, dtype=np.float64)
    norm = float(np.linalg.norm(q))
    if q.shape != (4,) or not math.isfinite(norm) or norm < 1e-12:
        raise CameraError(f"quaternion (w, x, y, z) must be 4 finite values, not all zero; got {q.tolist()}")
    w, x, y, z = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


CORNER_TO_CENTRE = np.array([[1.0, 0.0, -0.5], [0.0, 1.0, -0.5], [0.0, 0.0, 1.0]])
"""(3, 3) maps COLMAP pixel coordinates (corner origin) to the engine's (pixel-centre origin)."""


def intrinsics(camera: ColmapCamera, source: str) -> np.ndarray:
    """(3, 3) pinhole K of a COLMAP camera in COLMAP's pixel convention, refusing distorted models.

    Raises:
        CameraError: a fisheye/FOV model, or a distortion that moves a border pixel by more than
            :data:`MAX_DISTORTION_PX`; the message says how to undistort.
    """
    p = dict(zip(CAMERA_MODELS[MODEL_IDS[camera.model]][1], camera.params, strict=True))
    if camera.model not in PINHOLE_FAMILY:
        raise CameraError(
            f"{source}: camera {camera.camera_id} uses the {camera.model} model, which is not a pinhole "
            f"projection; {UNDISTORT_HINT}"
        )
    fx = p.get("fx", p.get("f"))
    fy = p.get("fy", p.get("f"))
    K = np.array([[fx, 0.0, p["cx"]], [0.0, fy, p["cy"]], [0.0, 0.0, 1.0]])
    shift = distortion_shift_px(camera, K)
    if shift > MAX_DISTORTION_PX:
        coeffs = ", ".join(f"{k}={v:g}" for k, v in p.items() if k not in ("f", "fx", "fy", "cx", "cy"))
        raise CameraError(
            f"{source}: camera {camera.camera_id} ({camera.model}, {coeffs}) is distorted: the distortion "
            f"moves border pixels by up to {shift:.2f} px (at most {MAX_DISTORTION_PX} px is accepted); "
            f"{UNDISTORT_HINT}"
        )
    return K


def distortion_shift_px(camera: ColmapCamera, K: np.ndarray) -> float:
    """Largest displacement in pixels the camera's distortion causes along the image border.

    Args:
        camera: a camera of the pinhole family (see :data:`PINHOLE_FAMILY`).
        K: (3, 3) its pinhole part.
    """
    names = CAMERA_MODELS[MODEL_IDS[camera.model]][1]
    p = {k: v for k, v in zip(names, camera.params, strict=True)}
    if camera.model in ("SIMPLE_PINHOLE", "PINHOLE"):
        return 0.0
    k1 = p.get("k1", p.get("k", 0.0))
    k2, k3 = p.get("k2", 0.0), p.get("k3", 0.0)
    k4, k5, k6 = p.get("k4", 0.0), p.get("k5", 0.0), p.get("k6", 0.0)
    p1, p2 = p.get("p1", 0.0), p.get("p2", 0.0)
    s = np.linspace(0.0, 1.0, 33)
    border = np.concatenate(
        [
            np.stack([s * camera.width, np.zeros_like(s)], 1),
            np.stack([s * camera.width, np.full_like(s, camera.height)], 1),
            np.stack([np.zeros_like(s), s * camera.height], 1),
            np.stack([np.full_like(s, camera.width), s * camera.height], 1),
        ]
    )
    x = (border[:, 0] - K[0, 2]) / K[0, 0]
    y = (border[:, 1] - K[1, 2]) / K[1, 1]
    r2 = x * x + y * y
    radial = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
    dx = x * (radial - 1) + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    dy = y * (radial - 1) + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return float(np.max(np.hypot(dx * K[0, 0], dy * K[1, 1])))


# ----------------------------------------------------------------------------- text


def _content_lines(path: Path) -> Iterator[tuple[int, str]]:
    """(line number, stripped line) of a text file, without ``#`` comments (blank lines kept)."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"{path}: cannot read COLMAP file ({exc})") from exc
    for n, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped.startswith("#"):
            yield n, stripped


def _numbers(tokens: list[str], kind: type, path: Path, n: int, what: str) -> list:
    try:
        return [kind(t) for t in tokens]
    except ValueError:
        raise SceneError(f"{path}:{n}: {what}: cannot parse {' '.join(tokens)!r} as numbers") from None


def _check_model(model: str, n_params: int, where: str) -> None:
    if model not in MODEL_IDS:
        raise CameraError(f"{where}: unknown COLMAP camera model {model!r} (known: {', '.join(MODEL_IDS)})")
    expected = len(CAMERA_MODELS[MODEL_IDS[model]][1])
    if n_params != expected:
        raise CameraError(f"{where}: camera model {model} takes {expected} parameters, got {n_params}")


def read_cameras_text(path: Path) -> dict[int, ColmapCamera]:
    """Read ``cameras.txt``: ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...`` per line."""
    cameras: dict[int, ColmapCamera] = {}
    for n, line in _content_lines(path):
        if not line:
            continue
        tokens = line.split()
        if len(tokens) < 5:
            raise SceneError(f"{path}:{n}: expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...', got {line!r}")
        cam_id, width, height = _numbers([tokens[0], tokens[2], tokens[3]], int, path, n, "id and size")
        params = _numbers(tokens[4:], float, path, n, "parameters")
        _check_model(tokens[1], len(params), f"{path}:{n}")
        if cam_id in cameras:
            raise SceneError(f"{path}:{n}: camera id {cam_id} appears twice")
        cameras[cam_id] = ColmapCamera(cam_id, tokens[1], width, height, tuple(params))
    return cameras


def read_images_text(path: Path) -> dict[int, ColmapImage]:
    """Read ``images.txt``: per image a header line and a (possibly empty) line of keypoints.

    Header: ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME``; keypoints: ``X Y POINT3D_ID`` triples.
    """
    images: dict[int, ColmapImage] = {}
    lines = list(_content_lines(path))
    i = 0
    while i < len(lines):
        n, header = lines[i]
        i += 1
        if not header:
            continue
        tokens = header.split(maxsplit=9)
        if len(tokens) != 10:
            raise SceneError(f"{path}:{n}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME', got {header!r}")
        image_id, camera_id = _numbers([tokens[0], tokens[8]], int, path, n, "image and camera id")
        pose = _numbers(tokens[1:8], float, path, n, "qvec and tvec")
        points_line = lines[i][1] if i < len(lines) else ""
        points_n = lines[i][0] if i < len(lines) else n + 1
        i += 1
        values = points_line.split()
        if len(values) % 3:
            raise SceneError(
                f"{path}:{points_n}: keypoints of image {image_id} must be 'X Y POINT3D_ID' triples, "
                f"got {len(values)} values"
            )
        xs = np.asarray(_numbers(values[0::3], float, path, points_n, "x"), dtype=np.float64)
        ys = np.asarray(_numbers(values[1::3], float, path, points_n, "y"), dtype=np.float64)
        ids = np.asarray(_numbers(values[2::3], int, path, points_n, "point3D id"), dtype=np.int64)
        if image_id in images:
            raise SceneError(f"{path}:{n}: image id {image_id} appears twice")
        images[image_id] = ColmapImage(
            image_id=image_id,
            qvec=np.asarray(pose[:4]),
            tvec=np.asarray(pose[4:]),
            camera_id=camera_id,
            name=tokens[9],
            xys=np.stack([xs, ys], 1).reshape(-1, 2),
            point3d_ids=ids,
        )
    return images


def read_points_text(path: Path) -> ColmapPoints:
    """Read ``points3D.txt``: ``POINT3D_ID X Y Z R G B ERROR (IMAGE_ID POINT2D_IDX)...`` per line."""
    ids, xyz, rgb, err, track_point, track_image = [], [], [], [], [], []
    for n, line in _content_lines(path):
        if not line:
            continue
        tokens = line.split()
        if len(tokens) < 8 or (len(tokens) - 8) % 2:
            raise SceneError(
                f"{path}:{n}: expected 'POINT3D_ID X Y Z R G B ERROR' and (IMAGE_ID POINT2D_IDX) pairs, "
                f"got {len(tokens)} values"
            )
        ids.append(_numbers(tokens[:1], int, path, n, "point id")[0])
        xyz.append(_numbers(tokens[1:4], float, path, n, "position"))
        rgb.append(_numbers(tokens[4:7], int, path, n, "colour"))
        err.append(_numbers(tokens[7:8], float, path, n, "error")[0])
        track = _numbers(tokens[8::2], int, path, n, "track image ids")
        track_image += track
        track_point += [len(ids) - 1] * len(track)
    return ColmapPoints(
        ids=np.asarray(ids, dtype=np.int64),
        xyz=np.asarray(xyz, dtype=np.float64).reshape(-1, 3),
        rgb=np.asarray(rgb, dtype=np.int64).clip(0, 255).astype(np.uint8).reshape(-1, 3),
        error=np.asarray(err, dtype=np.float64),
        track_point=np.asarray(track_point, dtype=np.int64),
        track_image=np.asarray(track_image, dtype=np.int64),
    )


# ----------------------------------------------------------------------------- binary


class _BinaryReader:
    """Sequential little-endian reads from a whole file, with truncation errors naming the offset."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            self.data = path.read_bytes()
        except OSError as exc:
            raise SceneError(f"{path}: cannot read COLMAP file ({exc})") from exc
        self.pos = 0

    def _need(self, size: int, what: str) -> None:
        if self.pos + size > len(self.data):
            raise SceneError(
                f"{self.path}: truncated at byte {self.pos} while reading {what} "
                f"(needs {size} bytes, {len(self.data) - self.pos} left)"
            )

    def unpack(self, fmt: str, what: str) -> tuple:
        size = struct.calcsize("<" + fmt)
        self._need(size, what)
        values = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += size
        return values

    def array(self, dtype: np.dtype, count: int, what: str) -> np.ndarray:
        size = dtype.itemsize * count
        self._need(size, what)
        out = np.frombuffer(self.data, dtype=dtype, count=count, offset=self.pos)
        self.pos += size
        return out

    def cstring(self, what: str) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise SceneError(f"{self.path}: truncated at byte {self.pos} while reading {what} (no terminating NUL)")
        raw = self.data[self.pos : end]
        self.pos = end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise SceneError(f"{self.path}: {what} at byte {self.pos} is not UTF-8: {raw!r}") from None

    def finish(self) -> None:
        if self.pos != len(self.data):
            raise SceneError(f"{self.path}: {len(self.data) - self.pos} unexpected bytes after the last record")


_KEYPOINT = np.dtype([("x", "<f8"), ("y", "<f8"), ("point3d_id", "<i8")])
_TRACK = np.dtype([("image_id", "<i4"), ("point2d_idx", "<i4")])


def read_cameras_binary(path: Path) -> dict[int, ColmapCamera]:
    """Read ``cameras.bin``: uint64 count, then per camera int32 id, int32 model, uint64 w, h, doubles."""
    r = _BinaryReader(path)
    (count,) = r.unpack("Q", "the camera count")
    cameras: dict[int, ColmapCamera] = {}
    for k in range(count):
        cam_id, model_id, width, height = r.unpack("iiQQ", f"camera #{k}")
        if model_id not in CAMERA_MODELS:
            raise CameraError(f"{path}: camera {cam_id} has unknown model id {model_id}")
        name, names = CAMERA_MODELS[model_id]
        params = r.unpack("d" * len(names), f"the parameters of camera {cam_id}")
        if cam_id in cameras:
            raise SceneError(f"{path}: camera id {cam_id} appears twice")
        cameras[cam_id] = ColmapCamera(cam_id, name, int(width), int(height), tuple(params))
    r.finish()
    return cameras


def read_images_binary(path: Path) -> dict[int, ColmapImage]:
    """Read ``images.bin``: uint64 count, then per image id, qvec, tvec, camera id, name, keypoints."""
    r = _BinaryReader(path)
    (count,) = r.unpack("Q", "the image count")
    images: dict[int, ColmapImage] = {}
    for k in range(count):
        image_id, qw, qx, qy, qz, tx, ty, tz, camera_id = r.unpack("idddddddi", f"image #{k}")
        name = r.cstring(f"the name of image {image_id}")
        (n_points,) = r.unpack("Q", f"the keypoint count of image {image_id}")
        kp = r.array(_KEYPOINT, n_points, f"the keypoints of image {image_id}")
        if image_id in images:
            raise SceneError(f"{path}: image id {image_id} appears twice")
        images[image_id] = ColmapImage(
            image_id=image_id,
            qvec=np.array([qw, qx, qy, qz]),
            tvec=np.array([tx, ty, tz]),
            camera_id=camera_id,
            name=name,
            xys=np.stack([kp["x"], kp["y"]], 1).astype(np.float64),
            point3d_ids=kp["point3d_id"].astype(np.int64),
        )
    r.finish()
    return images


def read_points_binary(path: Path) -> ColmapPoints:
    """Read ``points3D.bin``: uint64 count, then per point id, xyz, rgb, error and its track."""
    r = _BinaryReader(path)
    (count,) = r.unpack("Q", "the point count")
    ids = np.empty(count, np.int64)
    xyz = np.empty((count, 3), np.float64)
    rgb = np.empty((count, 3), np.uint8)
    err = np.empty(count, np.float64)
    track_point, track_image = [], []
    for k in range(count):
        pid, x, y, z, cr, cg, cb, e, n_track = r.unpack("QdddBBBdQ", f"point #{k}")
        track = r.array(_TRACK, n_track, f"the track of point {pid}")
        ids[k], xyz[k], rgb[k], err[k] = pid, (x, y, z), (cr, cg, cb), e
        track_point.append(np.full(n_track, k, np.int64))
        track_image.append(track["image_id"].astype(np.int64))
    r.finish()
    return ColmapPoints(
        ids=ids,
        xyz=xyz,
        rgb=rgb,
        error=err,
        track_point=np.concatenate(track_point) if track_point else np.zeros(0, np.int64),
        track_image=np.concatenate(track_image) if track_image else np.zeros(0, np.int64),
    )


# ----------------------------------------------------------------------------- model


def find_model_files(model_dir: Path) -> str:
    """``"bin"`` or ``"txt"``: which complete set of model files ``model_dir`` holds (binary preferred).

    Raises:
        SceneError: neither ``cameras/images/points3D.bin`` nor ``.txt`` is complete there.
    """
    for ext in ("bin", "txt"):
        if all((model_dir / f"{stem}.{ext}").is_file() for stem in ("cameras", "images", "points3D")):
            return ext
    present = sorted(p.name for p in model_dir.glob("*")) if model_dir.is_dir() else []
    raise SceneError(
        f"{model_dir}: not a COLMAP sparse model: expected cameras, images and points3D as .bin or .txt, "
        f"found {present or 'nothing'}"
    )


def read_model(model_dir: str | Path) -> ColmapModel:
    """Read a COLMAP sparse model folder (binary if present, else text) and check its references.

    Raises:
        SceneError: missing or malformed files, images referring to unknown cameras.
        CameraError: unknown camera models or wrong parameter counts.
    """
    model_dir = Path(model_dir)
    ext = find_model_files(model_dir)
    if ext == "bin":
        cameras = read_cameras_binary(model_dir / "cameras.bin")
        images = read_images_binary(model_dir / "images.bin")
        points = read_points_binary(model_dir / "points3D.bin")
    else:
        cameras = read_cameras_text(model_dir / "cameras.txt")
        images = read_images_text(model_dir / "images.txt")
        points = read_points_text(model_dir / "points3D.txt")
    images_file = model_dir / f"images.{ext}"
    if not images:
        raise SceneError(f"{images_file}: the model has no registered images")
    for image in images.values():
        if image.camera_id not in cameras:
            raise SceneError(
                f"{images_file}: image {image.image_id} ({image.name}) refers to camera {image.camera_id}, "
                f"which {model_dir / f'cameras.{ext}'} does not define"
            )
    return ColmapModel(path=model_dir, cameras=cameras, images=images, points=points)


def calibrated_images(model: ColmapModel, image_dir: Path) -> list[CalibratedImage]:
    """The model's images sorted by name, with pinhole cameras; each image file must exist at its size.

    Raises:
        CameraError: a distorted or non-pinhole camera, a non-rigid pose, an image of the wrong size.
        SceneError: an image file is missing or unreadable.
    """
    ext = find_model_files(model.path)
    out = []
    for image in sorted(model.images.values(), key=lambda im: im.name):
        camera = model.cameras[image.camera_id]
        source = f"{model.path / f'cameras.{ext}'}"
        K = CORNER_TO_CENTRE @ intrinsics(camera, source)
        path = image_dir / image.name
        check_image_size(path, camera.width, camera.height, f"{source}, camera {camera.camera_id}")
        calibrated = CalibratedImage(
            name=image.name,
            path=path,
            K=K,
            cam_T_world=image.cam_T_world,
            width=camera.width,
            height=camera.height,
        )
        calibrated.validate(f"{model.path / f'images.{ext}'}: image {image.image_id} ({image.name})")
        out.append(calibrated)
    return out


def _rows_of(ids: np.ndarray, table: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For (K,) ``ids`` looked up in (N,) unique ``table``: (K,) bool found, and the (F,) rows of the found ones."""
    order = np.argsort(table, kind="stable")
    pos = np.searchsorted(table[order], ids).clip(0, max(len(table) - 1, 0))
    found = (table[order][pos] == ids) if len(table) else np.zeros(len(ids), dtype=bool)
    return found, order[pos[found]]


def observed_points(model: ColmapModel, names: list[str]) -> np.ndarray:
    """(V, N) bool: whether image ``names[v]`` observes point ``model.points.ids[n]``.

    The union of the point tracks and the images' keypoint references; references to points that
    ``points3D`` does not hold, and track entries of images not in ``names``, are ignored.
    """
    pts = model.points
    visible = np.zeros((len(names), len(pts.ids)), dtype=bool)
    index_of_name = {name: v for v, name in enumerate(names)}
    pairs = [(im.image_id, index_of_name[im.name]) for im in model.images.values() if im.name in index_of_name]
    image_ids = np.array([image_id for image_id, _ in pairs], dtype=np.int64)
    views = np.array([v for _, v in pairs], dtype=np.int64)
    found, rows = _rows_of(pts.track_image, image_ids)
    visible[views[rows], pts.track_point[found]] = True
    for image_id, v in pairs:
        refs = model.images[image_id].point3d_ids
        _, point_rows = _rows_of(refs[refs >= 0], pts.ids)
        visible[v, point_rows] = True
    return visible


def find_model(src: str | Path, image_dir: str | Path | None = None) -> tuple[Path, Path]:
    """The sparse model folder and the image folder of a COLMAP source.

    ``src`` may be an undistorted workspace (``images/`` and ``sparse/`` or ``sparse/0/``, what
    ``colmap image_undistorter`` writes) or a model folder itself, whose images are then in
    ``image_dir`` or, by default, in ``../images`` (then ``../../images``) next to it.

    Raises:
        SceneError: no model found, or no image folder.
    """
    src = Path(src)
    if not src.is_dir():
        what = "is a file, not a folder" if src.exists() else "no such folder"
        raise SceneError(f"{src}: {what} (expected a COLMAP workspace or sparse model folder)")
    candidates = [src, src / "sparse", src / "sparse" / "0"]
    model_dir = next((c for c in candidates if c.is_dir() and _has_model(c)), None)
    if model_dir is None:
        raise SceneError(
            f"{src}: no COLMAP sparse model here or in sparse/ or sparse/0/ (expected cameras, images and "
            f"points3D as .bin or .txt; found {sorted(p.name for p in src.iterdir()) or 'nothing'})"
        )
    if image_dir is not None:
        images = Path(image_dir)
    else:
        guesses = [src / "images", model_dir.parent / "images", model_dir.parent.parent / "images"]
        images = next((g for g in guesses if g.is_dir()), guesses[0])
    if not images.is_dir():
        raise SceneError(f"{images}: image folder not found for the COLMAP model {model_dir}; pass --images")
    return model_dir, images


def _has_model(folder: Path) -> bool:
    try:
        find_model_files(folder)
    except SceneError:
        return False
    return True


def import_colmap(
    src: str | Path,
    out_dir: str | Path,
    options: ImportOptions | None = None,
    *,
    image_dir: str | Path | None = None,
    box: tuple[np.ndarray, np.ndarray] | None = None,
    depth_range: tuple[float, float] | None = None,
    source_format: str = "colmap",
    source: str | None = None,
) -> ImportResult:
    """Convert a COLMAP model (text or binary, undistorted images) into an MVSNet scene.

    Depth ranges come from the percentiles of the sparse points each image observes (or from
    ``box`` / ``depth_range`` when given); source views from baseline-angle scores of shared points.

    Args:
        src: workspace or model folder (see :func:`find_model`).
        out_dir: the scene folder to write.
        options: size, pair and range options (defaults when None).
        image_dir: the image folder, when not found next to the model.
        box: ``(box_min, box_max)``, each (3,), a world bounding box.
        depth_range: one range for every view.
        source_format: recorded in ``import.json`` (``images`` when the model came from :mod:`mvs.sfm`).
        source: recorded in ``import.json`` (default: the model folder).

    Raises:
        SceneError, CameraError, ConfigError: as :func:`read_model`, :func:`calibrated_images`
            and :func:`mvs.importers.scene_writer.write_imported_scene`.
    """
    model_dir, images_dir = find_model(src, image_dir)
    model = read_model(model_dir)
    images = calibrated_images(model, images_dir)
    geometry = SceneGeometry(
        points=model.points.xyz,
        visible=observed_points(model, [im.name for im in images]),
        box_min=None if box is None else box[0],
        box_max=None if box is None else box[1],
        depth_range=depth_range,
    )
    return write_imported_scene(
        images,
        geometry,
        out_dir,
        options or ImportOptions(),
        source_format=source_format,
        source=source or str(model_dir),
    )
