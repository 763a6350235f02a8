"""Projection-matrix sets: one line per image giving its camera, e.g. Middlebury ``*_par.txt``.

Accepted line forms (after an optional first line holding the image count)::

    NAME k11 k12 k13 k21 k22 k23 k31 k32 k33 r11 r12 r13 r21 r22 r23 r31 r32 r33 t1 t2 t3
    NAME p11 p12 p13 p14 p21 p22 p23 p24 p31 p32 p33 p34

The first is Middlebury's: P = K [R | t] with x_cam = R X + t (world -> camera). The second gives the
(3, 4) projection P itself, split here into K, R and t by an RQ decomposition. Image files are
looked up relative to the set file's folder. Pixel coordinates: integer values at pixel centres.

A bounding box (Middlebury gives one per data set in its ``README.txt``) makes the depth ranges tight;
:func:`read_bounding_box` finds it in such a text.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from mvs.check import check_shape
from mvs.errors import CameraError, SceneError
from mvs.importers.calibrated_image import CalibratedImage, rigid_transform
from mvs.importers.scene_writer import ImportOptions, ImportResult, SceneGeometry, write_imported_scene
from mvs.io.images import image_size

_TRIPLE = re.compile(r"\(\s*([-+0-9.eE]+)[\s,]+([-+0-9.eE]+)[\s,]+([-+0-9.eE]+)\s*\)")


def decompose_projection(P: np.ndarray, source: str = "projection") -> tuple[np.ndarray, np.ndarray]:
    """Split a (3, 4) projection into K (3, 3, upper triangular, positive diagonal, K[2, 2] = 1)
    and cam_T_world (4, 4) with a proper rotation, such that P ~ K [R | t] up to scale.

    Raises:
        CameraError: the left 3x3 block of P is singular.
    """
    check_shape(P, "3 4", "P")
    M = np.asarray(P[:, :3], dtype=np.float64)
    if not np.all(np.isfinite(P)) or abs(np.linalg.det(M)) <= 1e-12 * np.abs(M).max() ** 3:
        raise CameraError(
            f"{source}: the left 3x3 block of the projection matrix is singular or not finite: {M.tolist()}"
        )
    # The sign of P is free: choose it so that R is a rotation (det > 0) once K has a positive diagonal.
    sign = np.sign(np.linalg.det(M))
    M, p4 = M * sign, np.asarray(P[:, 3], dtype=np.float64) * sign
    # RQ decomposition through QR of the row-reversed transpose.
    flip = np.eye(3)[::-1]
    Q, U = np.linalg.qr((flip @ M).T)
    K = flip @ U.T @ flip
    R = flip @ Q.T
    fix = np.diag(np.sign(np.diag(K)))
    K, R = K @ fix, fix @ R
    t = np.linalg.solve(K, p4)
    scale = K[2, 2]
    return K / scale, rigid_transform(R, t)


def _numbers(tokens: list[str], path: Path, n: int) -> list[float]:
    try:
        return [float(t) for t in tokens]
    except ValueError:
        raise SceneError(f"{path}:{n}: cannot parse {' '.join(tokens)!r} as numbers") from None


def read_projection_set(path: str | Path, image_dir: str | Path | None = None) -> list[CalibratedImage]:
    """Read a projection-matrix set; every image must exist (in ``image_dir``, default: the file's folder).

    Raises:
        SceneError: malformed lines, a count that does not match, missing or unreadable images.
        CameraError: an impossible camera (singular K, a reflection in R).
    """
    path = Path(path)
    image_dir = path.parent if image_dir is None else Path(image_dir)
    try:
        lines = [(n, ln.split()) for n, ln in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)]
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"{path}: cannot read projection set ({exc})") from exc
    rows = [(n, tokens) for n, tokens in lines if tokens and not tokens[0].startswith("#")]
    if not rows:
        raise SceneError(f"{path}: empty projection set")
    declared = None
    if len(rows[0][1]) == 1:
        n, (token,) = rows[0]
        if not token.isdigit():
            raise SceneError(f"{path}:{n}: first line must be the image count or a camera line, got {token!r}")
        declared, rows = int(token), rows[1:]
    if declared is not None and declared != len(rows):
        raise SceneError(f"{path}: first line says {declared} images, the file has {len(rows)} camera lines")
    out = []
    for n, tokens in rows:
        name, values = tokens[0], _numbers(tokens[1:], path, n)
        source = f"{path}:{n}"
        if len(values) == 21:
            K = np.asarray(values[:9]).reshape(3, 3)
            cam_T_world = rigid_transform(np.asarray(values[9:18]).reshape(3, 3), np.asarray(values[18:]))
        elif len(values) == 12:
            K, cam_T_world = decompose_projection(np.asarray(values).reshape(3, 4), source)
        else:
            raise SceneError(
                f"{source}: expected NAME and 21 numbers (K, R, t) or 12 numbers (P), got {len(values)} numbers"
            )
        image_path = image_dir / name
        width, height = image_size(image_path)
        image = CalibratedImage(name, image_path, K, cam_T_world, width, height)
        image.validate(f"{source} ({name})")
        out.append(image)
    return out


def read_bounding_box(path: str | Path) -> tuple[np.ndarray, np.ndarray] | None:
    """The box of the first two ``(x y z)`` triples after a line mentioning "bounding box", or None.

    Returns:
        ``(box_min, box_max)``, each (3,), the per-axis minimum and maximum of the two triples.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise SceneError(f"{path}: cannot read ({exc})") from exc
    at = text.lower().find("bounding box")
    if at < 0:
        return None
    triples = _TRIPLE.findall(text[at:])
    if len(triples) < 2:
        return None
    try:
        a, b = (np.array([float(x) for x in t]) for t in triples[:2])
    except ValueError:
        return None
    return np.minimum(a, b), np.maximum(a, b)


def find_projection_set(src: str | Path) -> Path:
    """The set file: ``src`` itself, or the single ``*_par.txt`` in the folder ``src``.

    Raises:
        SceneError: nothing or more than one candidate.
    """
    src = Path(src)
    if src.is_file():
        return src
    if not src.is_dir():
        raise SceneError(f"{src}: no such file or folder")
    found = sorted(src.glob("*_par.txt"))
    if len(found) != 1:
        listed = ", ".join(p.name for p in found) or "none"
        raise SceneError(f"{src}: expected exactly one *_par.txt projection set, found {listed}; name the file")
    return found[0]


def import_projection_set(
    src: str | Path,
    out_dir: str | Path,
    options: ImportOptions | None = None,
    *,
    image_dir: str | Path | None = None,
    box: tuple[np.ndarray, np.ndarray] | None = None,
    depth_range: tuple[float, float] | None = None,
    readme: str | Path | None = None,
) -> ImportResult:
    """Convert a projection-matrix set (e.g. Middlebury) into an MVSNet scene.

    The depth range comes from ``depth_range``, else from ``box``, else from the bounding box found
    in ``readme`` (default: ``README.txt`` beside the set file, as Middlebury ships it), else from the
    cameras' layout (rough; the result then carries a warning). Source views are scored on points
    sampled in the box (or along the cameras' rays).

    Args:
        src: the set file, or a folder with a single ``*_par.txt``.
        out_dir: the scene folder to write.
        box: ``(box_min, box_max)``, each (3,), a world bounding box.

    Raises:
        SceneError, CameraError, ConfigError: as :func:`read_projection_set` and
            :func:`mvs.importers.scene_writer.write_imported_scene`.
    """
    set_path = find_projection_set(src)
    images = read_projection_set(set_path, image_dir)
    if box is None and depth_range is None:
        readme_path = Path(readme) if readme is not None else set_path.parent / "README.txt"
        if readme_path.is_file():
            box = read_bounding_box(readme_path)
    geometry = SceneGeometry(
        box_min=None if box is None else box[0],
        box_max=None if box is None else box[1],
        depth_range=depth_range,
    )
    return write_imported_scene(
        images, geometry, out_dir, options or ImportOptions(), source_format="projection set", source=str(set_path)
    )
