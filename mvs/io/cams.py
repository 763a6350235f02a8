"""MVSNet camera files: ``cams/{id:08d}_cam.txt``.

Layout::

    extrinsic
    r11 r12 r13 t1          <- 4x4 cam_T_world (world -> camera)
    ...
    0 0 0 1

    intrinsic
    fx 0 cx                 <- 3x3 K, pixels
    0 fy cy
    0 0 1

    DEPTH_MIN DEPTH_INTERVAL [NUM_DEPTH [DEPTH_MAX]]

Readers accept 2, 3 or 4 values on the depth line. With 2 values the range ends at
``DEPTH_MIN + 191 * DEPTH_INTERVAL`` (the MVSNet convention of 192 planes); with 3 values at
``DEPTH_MIN + (NUM_DEPTH - 1) * DEPTH_INTERVAL``; with 4 values at ``DEPTH_MAX``.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from mvs.check import check_shape
from mvs.errors import CameraError

ORTHONORMAL_TOL = 1e-3
DEFAULT_NUM_DEPTH = 192
"""The plane count of a depth line in MVSNet's DTU convention (``DEPTH_MIN DEPTH_INTERVAL`` implies 192
planes): the file format's default, deliberately not the engine's (a run's planes: :data:`mvs.params.NUM_DEPTH`)."""


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """(3, 3) float64 intrinsics for an image resized by (sx, sy): the one rule of the engine and the importers.

    Convention: integer pixel coordinates are pixel centres (OpenCV/MVSNet), so a pixel centre u of the
    original maps to ``(u + 0.5) * s - 0.5``: focal lengths (and the skew) scale as ``f' = f * s`` and the
    principal point as ``c' = (c + 0.5) * s - 0.5 = c * s + (s - 1) / 2`` (the half-pixel term included).

    Args:
        K: (3, 3) intrinsics of the original image.
    """
    check_shape(K, "3 3", "K")
    out = np.array(K, dtype=np.float64)
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[1, 1] *= sy
    out[0, 2] = (out[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (out[1, 2] + 0.5) * sy - 0.5
    return out


@dataclass(frozen=True)
class Camera:
    """A pinhole camera with its depth range.

    Attributes:
        K: (3, 3) float64 intrinsics in pixels of the image it belongs to.
        cam_T_world: (4, 4) float64 rigid transform, world -> camera.
        depth_min: nearest depth of the scene in this view, metric, > 0.
        depth_max: farthest depth, > depth_min.
    """

    K: np.ndarray
    cam_T_world: np.ndarray
    depth_min: float
    depth_max: float

    @property
    def world_T_cam(self) -> np.ndarray:
        """(4, 4) camera -> world."""
        return np.linalg.inv(self.cam_T_world)

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates."""
        R, t = self.cam_T_world[:3, :3], self.cam_T_world[:3, 3]
        return -R.T @ t

    def projection(self) -> np.ndarray:
        """(4, 4) pixel_P_world: K applied to the first three rows of cam_T_world, last row [0 0 0 1]."""
        P = np.eye(4)
        P[:3, :4] = self.K @ self.cam_T_world[:3, :4]
        return P

    def scaled(self, sx: float, sy: float) -> Camera:
        """The same camera for an image resized by (sx, sy) (:func:`scale_intrinsics`)."""
        return replace(self, K=scale_intrinsics(self.K, sx, sy))

    def cropped(self, x0: float, y0: float) -> Camera:
        """The same camera for an image cropped at its top-left corner (x0, y0)."""
        K = self.K.copy()
        K[0, 2] -= x0
        K[1, 2] -= y0
        return replace(self, K=K)


def _floats(tokens: list[str], path: Path, line_no: int, what: str) -> list[float]:
    try:
        values = [float(t) for t in tokens]
    except ValueError as exc:
        raise CameraError(f"{path}:{line_no}: {what}: cannot parse {' '.join(tokens)!r} as numbers") from exc
    return values


def _check_intrinsics(K: np.ndarray, source: str) -> None:
    """Refuse a K (3, 3) that is not a finite, invertible pinhole matrix; ``source`` starts the message."""
    if K.shape != (3, 3):
        raise CameraError(f"{source}: intrinsic K must be 3x3, got {K.shape}")
    if not np.all(np.isfinite(K)):
        raise CameraError(f"{source}: intrinsic K has non-finite values: {K.tolist()}")
    if abs(np.linalg.det(K)) < 1e-9 or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CameraError(f"{source}: intrinsic K is singular or has non-positive focal lengths: {K.tolist()}")
    if not np.allclose(K[2], [0, 0, 1], atol=1e-6):
        raise CameraError(f"{source}: last row of K must be [0 0 1], got {K[2].tolist()}")


def _check_extrinsic(cam_T_world: np.ndarray, source: str) -> None:
    """Refuse a (4, 4) world -> camera matrix that is not a finite rigid transform."""
    if cam_T_world.shape != (4, 4):
        raise CameraError(f"{source}: extrinsic must be 4x4, got {cam_T_world.shape}")
    if not np.all(np.isfinite(cam_T_world)):
        raise CameraError(f"{source}: extrinsic has non-finite values: {cam_T_world.tolist()}")
    R = cam_T_world[:3, :3]
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    if err > ORTHONORMAL_TOL or np.linalg.det(R) < 0:
        raise CameraError(
            f"{source}: rotation of the extrinsic is not orthonormal (|R R^T - I| = {err:.2g}, "
            f"det = {np.linalg.det(R):.4f}); expected a rigid world->camera transform"
        )
    if not np.allclose(cam_T_world[3], [0, 0, 0, 1], atol=1e-6):
        raise CameraError(f"{source}: last row of the extrinsic must be [0 0 0 1], got {cam_T_world[3].tolist()}")


def _check_depth_range(depth_min: float, depth_max: float, source: str) -> None:
    """Refuse a depth range that is not finite, not positive or empty."""
    if not (math.isfinite(depth_min) and math.isfinite(depth_max)):
        raise CameraError(f"{source}: depth range is not finite ({depth_min}, {depth_max})")
    if depth_min <= 0:
        raise CameraError(f"{source}: depth_min must be > 0, got {depth_min}")
    if depth_min >= depth_max:
        raise CameraError(f"{source}: depth_min {depth_min} must be < depth_max {depth_max}")


def validate_camera(cam: Camera, source: str) -> None:
    """Refuse a physically impossible camera; ``source`` (a file name) starts the message.

    Raises:
        CameraError: non-finite values, singular K, non-orthonormal rotation, bad depth range.
    """
    _check_intrinsics(cam.K, source)
    _check_extrinsic(cam.cam_T_world, source)
    _check_depth_range(cam.depth_min, cam.depth_max, source)


def read_cam(path: str | os.PathLike) -> Camera:
    """Read and validate an MVSNet camera file.

    Raises:
        CameraError: naming the file, the line and what is wrong.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except (OSError, UnicodeDecodeError) as exc:
        raise CameraError(f"{path}: cannot read camera file ({exc})") from exc
    lines = [(i + 1, ln.strip()) for i, ln in enumerate(text.splitlines())]
    content = [(n, ln) for n, ln in lines if ln]

    def section(keyword: str, rows: int, cols: int) -> tuple[np.ndarray, int, int]:
        """The matrix after ``keyword``, the line number of the keyword, the index after the matrix."""
        idx = next((k for k, (_, ln) in enumerate(content) if ln.lower() == keyword), None)
        if idx is None:
            raise CameraError(f"{path}: missing '{keyword}' section")
        if idx + rows >= len(content):
            raise CameraError(f"{path}:{content[idx][0]}: '{keyword}' needs {rows} rows of {cols} numbers")
        mat = []
        for n, ln in content[idx + 1 : idx + 1 + rows]:
            vals = _floats(ln.split(), path, n, keyword)
            if len(vals) != cols:
                raise CameraError(f"{path}:{n}: {keyword} row needs {cols} numbers, got {len(vals)}: {ln!r}")
            mat.append(vals)
        return np.asarray(mat, dtype=np.float64), content[idx][0], idx + 1 + rows

    E, e_line, _ = section("extrinsic", 4, 4)
    K, k_line, after_k = section("intrinsic", 3, 3)
    _check_extrinsic(E, f"{path}:{e_line}")
    _check_intrinsics(K, f"{path}:{k_line}")
    if after_k >= len(content):
        raise CameraError(f"{path}: missing depth line (DEPTH_MIN DEPTH_INTERVAL [NUM_DEPTH [DEPTH_MAX]])")
    n, ln = content[after_k]
    vals = _floats(ln.split(), path, n, "depth line")
    if len(vals) not in (2, 3, 4):
        raise CameraError(f"{path}:{n}: depth line needs 2, 3 or 4 values, got {len(vals)}: {ln!r}")
    dmin, interval = vals[0], vals[1]
    if len(vals) == 4:
        dmax = vals[3]
    else:
        num = vals[2] if len(vals) == 3 else DEFAULT_NUM_DEPTH
        if len(vals) == 3 and not (math.isfinite(num) and num >= 2 and num == int(num)):
            raise CameraError(f"{path}:{n}: NUM_DEPTH must be an integer >= 2, got {vals[2]}")
        dmax = dmin + (num - 1) * interval
    _check_depth_range(float(dmin), float(dmax), f"{path}:{n}")
    return Camera(K=K, cam_T_world=E, depth_min=float(dmin), depth_max=float(dmax))


def format_cam(cam: Camera, num_depth: int = DEFAULT_NUM_DEPTH) -> str:
    """The text of an MVSNet camera file with a 4-value depth line."""
    rows = ["extrinsic"]
    rows += [" ".join(f"{v:.10g}" for v in r) for r in cam.cam_T_world]
    rows += ["", "intrinsic"]
    rows += [" ".join(f"{v:.10g}" for v in r) for r in cam.K]
    interval = (cam.depth_max - cam.depth_min) / max(num_depth - 1, 1)
    rows += ["", f"{cam.depth_min:.10g} {interval:.10g} {num_depth} {cam.depth_max:.10g}", ""]
    return "\n".join(rows)


def write_cam(path: str | os.PathLike, cam: Camera, num_depth: int = DEFAULT_NUM_DEPTH) -> None:
    """Write an MVSNet camera file atomically."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(format_cam(cam, num_depth))
    os.replace(tmp, path)
