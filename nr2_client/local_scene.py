"""The scene to send, checked on this machine with the server's own loader before any byte moves.

A folder is used in place; an archive (zip, or tar, plain or compressed) is unpacked into a
temporary folder first, safely (no absolute paths, no ``..``, no links), and a scene inside one
top-level folder is taken from there, as the server does. Then :func:`mvs.scene.load_scene`
(what the server runs on commit) validates it, and the files the server accepts are listed
with their sizes and SHA-256; other files (notes, ``import.json``) stay behind.
"""

from __future__ import annotations

import re
import shutil
import tarfile
import tempfile
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

from mvs.errors import SceneError
from mvs.scene import CAM_DIR, CAM_NAME, GT_DEPTH_DIR, GT_POINTS_FILE, IMAGE_DIR, IMAGE_NAME, PAIR_FILE, load_scene
from mvs.sfm.photos import list_photos
from nr2_client.client import sha256_of

_GT_DEPTH_NAME = re.compile(r"^\d{8}\.pfm$")
_ARCHIVE_JUNK = re.compile(r"(^|/)(__MACOSX/.*|\.DS_Store|Thumbs\.db|desktop\.ini|\._[^/]*)$")


@dataclass(frozen=True)
class SceneFile:
    """One file to upload: its path inside the scene, where it is here, its size and SHA-256."""

    path: str
    local: Path
    size: int
    sha256: str


@dataclass
class LocalScene:
    """A validated scene ready to upload.

    Attributes:
        source: what the user named (a folder or an archive).
        root: the scene folder (a temporary one for an archive; see :meth:`cleanup`).
        files: the files to upload, sorted by path.
        views: views of the scene; ``selected``: the views the job will reconstruct.
        left_out: files of the folder that are not part of a scene and are not sent.
    """

    source: Path
    root: Path
    files: list[SceneFile]
    views: int
    selected: int
    left_out: list[str] = field(default_factory=list)
    _temporary: Path | None = None

    @property
    def total_bytes(self) -> int:
        return sum(f.size for f in self.files)

    def cleanup(self) -> None:
        """Remove the unpacked archive, if any."""
        if self._temporary is not None:
            shutil.rmtree(self._temporary, ignore_errors=True)
            self._temporary = None

    def __enter__(self) -> LocalScene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.cleanup()


def is_scene_file(path: str) -> bool:
    """Whether ``path`` (inside the scene, ``/``-separated) is a file the server accepts."""
    parts = PurePosixPath(path).parts
    if len(parts) == 1:
        return parts[0] in (PAIR_FILE, GT_POINTS_FILE)
    if len(parts) != 2:
        return False
    folder, name = parts
    if folder == IMAGE_DIR:
        return IMAGE_NAME.match(name) is not None
    if folder == CAM_DIR:
        return CAM_NAME.match(name) is not None
    return folder == GT_DEPTH_DIR and _GT_DEPTH_NAME.match(name) is not None


def _member_path(name: str, archive: Path) -> str | None:
    """The relative path of an archive member, None for directories and junk; refuses unsafe names."""
    clean = name[2:] if name.startswith("./") else name
    if not clean or clean.endswith("/") or _ARCHIVE_JUNK.search(clean):
        return None
    parts = PurePosixPath(clean).parts
    if clean.startswith("/") or "\\" in clean or ".." in parts or re.match(r"^[A-Za-z]:", clean):
        raise SceneError(f"{archive}: member {name!r} has an unsafe path (absolute, '..' or a backslash)")
    return "/".join(parts)


def unpack_archive(archive: Path, dest: Path) -> Path:
    """Unpack a zip or tar scene archive into ``dest``; return the scene folder inside it.

    Raises:
        SceneError: not an archive, corrupt, links or unsafe member names.
    """
    try:
        if zipfile.is_zipfile(archive):
            with zipfile.ZipFile(archive) as zf:
                for info in zf.infolist():
                    if (info.external_attr >> 16) & 0o170000 == 0o120000:
                        raise SceneError(f"{archive}: member {info.filename!r} is a symbolic link")
                    path = _member_path(info.filename, archive)
                    if path is None or info.is_dir():
                        continue
                    target = dest / path
                    target.parent.mkdir(parents=True, exist_ok=True)
                    with zf.open(info) as src, open(target, "wb") as out:
                        shutil.copyfileobj(src, out, 1024 * 1024)
        else:
            with tarfile.open(archive, "r:*") as tf:
                for info in tf:
                    if info.isdir():
                        continue
                    if not info.isreg():
                        raise SceneError(f"{archive}: member {info.name!r} is a link or special file")
                    path = _member_path(info.name, archive)
                    if path is None:
                        continue
                    target = dest / path
                    target.parent.mkdir(parents=True, exist_ok=True)
                    src = tf.extractfile(info)
                    assert src is not None  # a regular member always has content
                    with src, open(target, "wb") as out:
                        shutil.copyfileobj(src, out, 1024 * 1024)
    except (zipfile.BadZipFile, tarfile.TarError, EOFError, OSError) as exc:
        raise SceneError(f"{archive}: not a readable zip or tar archive ({exc})") from exc
    entries = [p for p in dest.iterdir()]
    if len(entries) == 1 and entries[0].is_dir() and entries[0].name not in (IMAGE_DIR, CAM_DIR, GT_DEPTH_DIR):
        return entries[0]
    return dest


def open_scene(source: str | Path, views: Sequence[int] | None = None, work_dir: Path | None = None) -> LocalScene:
    """Validate a scene folder or archive with :func:`mvs.scene.load_scene` and list its files.

    Args:
        source: a scene folder (``images/``, ``cams/``, ``pair.txt``) or an archive of one; or photos
            without cameras, directly in the folder or in its ``images/`` (the server runs structure
            from motion first), sent as ``images/NAME``.
        views: the views the job will reconstruct (None: all), checked like the server does.
        work_dir: where to unpack an archive (default: the system's temporary folder).

    Raises:
        SceneError, CameraError: what the loader found, naming the file and line.
    """
    source = Path(source)
    temporary = None
    if source.is_dir():
        root = source
    elif source.is_file():
        temporary = Path(tempfile.mkdtemp(prefix="nr2-scene-", dir=work_dir))
        try:
            root = unpack_archive(source, temporary)
        except BaseException:
            shutil.rmtree(temporary, ignore_errors=True)
            raise
    else:
        raise SceneError(f"{source}: no such scene folder or archive")
    try:
        if not (root / CAM_DIR).exists() and not (root / PAIR_FILE).exists():
            return _photo_scene(source, root, views, temporary)
        scene = load_scene(root, views=views)
        files, left_out = [], []
        for path in sorted(p for p in root.rglob("*") if p.is_file()):
            rel = path.relative_to(root).as_posix()
            if is_scene_file(rel):
                files.append(SceneFile(rel, path, path.stat().st_size, sha256_of(path)))
            else:
                left_out.append(rel)
        views_total = sum(1 for f in files if f.path.startswith(IMAGE_DIR + "/"))
        return LocalScene(source, root, files, views_total, len(scene.views), left_out, temporary)
    except BaseException:
        if temporary is not None:
            shutil.rmtree(temporary, ignore_errors=True)
        raise


def _photo_scene(source: Path, root: Path, views: Sequence[int] | None, temporary: Path | None) -> LocalScene:
    """Photos without cameras (:func:`mvs.sfm.photos.list_photos` checks them), uploaded as ``images/NAME``.

    Raises:
        SceneError: ``views`` given (ids exist only after structure from motion), or bad photos.
    """
    if views is not None:
        raise SceneError(
            f"{source}: photos without cameras get view ids only after structure from motion; drop the views parameter"
        )
    photos = list_photos(root)
    sent = {p.path for p in photos}
    files = [SceneFile(f"{IMAGE_DIR}/{p.name}", p.path, p.path.stat().st_size, sha256_of(p.path)) for p in photos]
    left_out = sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file() and p not in sent)
    return LocalScene(source, root, files, len(photos), len(photos), left_out, temporary)
