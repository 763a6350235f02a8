"""Receiving scenes: the names a scene may contain, safe archive extraction, and streaming request
bodies to disk with every limit checked while the bytes arrive.

Nothing is ever written outside the destination folder of one job: a name is accepted only when it
is relative, has no ``..``, ``.`` or empty parts, no backslash and no control character, and
matches one of the scene's file patterns; links and special files in archives are refused; the
bytes actually decompressed are counted against the limits (an archive's declared sizes are not
trusted).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import stat
import tarfile
import zipfile
import zlib
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import anyio
from python_multipart.exceptions import FormParserError
from python_multipart.multipart import MultipartParser, parse_options_header

from service.errors import InvalidRequest, InvalidUpload, PayloadTooLarge
from service.settings import Settings
from service.store.jobstore import FileEntry

CHUNK = 1024 * 1024
MAX_NAME_LENGTH = 255
MAX_PARAMS_BYTES = 64 * 1024

SCENE_PATTERNS: list[tuple[re.Pattern[str], str]] = [
    (re.compile(r"^images/\d{8}\.(jpg|jpeg|png)$", re.IGNORECASE), "images/{id:08d}.jpg|jpeg|png"),
    # Photos without cameras (no cams/, no pair.txt): any plain name, as mvs.sfm.photos.PHOTO_NAME accepts.
    (
        re.compile(r"^images/[A-Za-z0-9][A-Za-z0-9._+-]{0,200}\.(jpg|jpeg|png)$", re.IGNORECASE),
        "images/NAME.jpg|jpeg|png (photos without cameras)",
    ),
    (re.compile(r"^cams/\d{8}_cam\.txt$"), "cams/{id:08d}_cam.txt"),
    (re.compile(r"^pair\.txt$"), "pair.txt"),
    (re.compile(r"^gt_depths/\d{8}\.pfm$"), "gt_depths/{id:08d}.pfm"),
    (re.compile(r"^gt_points\.ply$"), "gt_points.ply"),
]
"""The files a scene may hold (the MVSNet layout of ``mvs.scene``)."""

ALLOWED_NAMES = ", ".join(label for _, label in SCENE_PATTERNS)

ARCHIVE_JUNK = re.compile(r"(^|/)(__MACOSX/.*|\.DS_Store|Thumbs\.db|desktop\.ini|\._[^/]*)$")
"""Files archivers add on their own; skipped in archives (never stored)."""

MAGIC_HEAD = bytes(8)
"""Enough leading bytes to recognise every format of MAGIC."""

MAGIC: list[tuple[re.Pattern[str], tuple[bytes, ...], str]] = [
    (re.compile(r"\.(jpg|jpeg)$", re.IGNORECASE), (b"\xff\xd8\xff",), "a JPEG image"),
    (re.compile(r"\.png$", re.IGNORECASE), (b"\x89PNG\r\n\x1a\n",), "a PNG image"),
    (re.compile(r"\.pfm$"), (b"Pf", b"PF"), "a PFM depth map"),
    (re.compile(r"\.ply$"), (b"ply",), "a PLY point cloud"),
]


@dataclass(frozen=True)
class UploadLimits:
    max_upload_bytes: int
    max_file_bytes: int
    max_files: int
    max_compression_ratio: float = 100.0
    """A member (and the archive as a whole) may expand at most this many times its compressed size."""

    @classmethod
    def from_settings(cls, settings: Settings) -> UploadLimits:
        return cls(
            settings.max_upload_bytes, settings.max_file_bytes, settings.max_files, settings.max_compression_ratio
        )


MEMBER_RATIO_FLOOR = 64 * 1024
ARCHIVE_RATIO_FLOOR = 1024 * 1024
"""Bytes a member, and an archive, may always expand to whatever the ratio (small text files and
masked depth maps compress far better than images)."""


def safe_relative_path(name: str, where: str = "") -> str:
    """``name`` as a clean relative path, or an error naming it.

    Raises:
        InvalidUpload: empty or too long, control characters, backslashes, absolute (``/x``,
            ``C:``), ``..``, ``.`` or empty components.
    """
    label = f"{where}{name!r}"
    if not name or len(name) > MAX_NAME_LENGTH:
        raise InvalidUpload(f"{label}: a file name must have 1 to {MAX_NAME_LENGTH} characters")
    if any(ord(c) < 32 or ord(c) == 127 for c in name):
        raise InvalidUpload(f"{label}: control characters are not allowed in file names")
    if "\\" in name:
        raise InvalidUpload(f"{label}: backslashes are not allowed in file names (use '/' between folders)")
    if name.startswith("/") or re.match(r"^[A-Za-z]:", name):
        raise InvalidUpload(f"{label}: absolute paths are not allowed; names must be relative to the scene")
    trimmed = name[2:] if name.startswith("./") else name
    parts = trimmed.split("/")
    if ".." in parts:
        raise InvalidUpload(f"{label}: '..' is not allowed in file names (it would leave the scene folder)")
    if any(p in ("", ".") for p in parts):
        raise InvalidUpload(f"{label}: empty or '.' path components are not allowed")
    return "/".join(parts)


def check_scene_path(name: str, where: str = "") -> str:
    """The normalised scene path for ``name``, or an error naming it.

    Raises:
        InvalidUpload: unsafe (see :func:`safe_relative_path`) or not a file of a scene.
    """
    path = safe_relative_path(name, where)
    if not any(pattern.match(path) for pattern, _ in SCENE_PATTERNS):
        raise InvalidUpload(f"{where}{name!r}: not a file of an MVSNet scene (expected {ALLOWED_NAMES})")
    return path


def check_magic(path: str, head: bytes, where: str = "") -> None:
    """Refuse a file whose first bytes do not match its extension (a text file named .jpg).

    Raises:
        InvalidUpload: naming the file and what it should have been.
    """
    for pattern, magics, what in MAGIC:
        if pattern.search(path):
            if not any(head.startswith(m) for m in magics):
                shown = head[:8].hex(" ") if head else "nothing (empty file)"
                raise InvalidUpload(f"{where}{path}: not {what} (it starts with {shown})")
            return


def _safe_target(dest: Path, path: str) -> Path:
    target = (dest / path).resolve()
    if not target.is_relative_to(dest.resolve()):
        raise InvalidUpload(f"{path!r}: resolves outside the scene folder")
    return target


class _Counter:
    """Counts written bytes against the per-file and total limits."""

    def __init__(self, limits: UploadLimits, already: int = 0) -> None:
        self.limits = limits
        self.total = already

    def add(self, path: str, file_bytes: int, chunk: int, where: str) -> None:
        self.total += chunk
        if file_bytes > self.limits.max_file_bytes:
            raise PayloadTooLarge(
                f"{where}{path}: expands past {self.limits.max_file_bytes} bytes, the limit for one file"
            )
        if self.total > self.limits.max_upload_bytes:
            raise PayloadTooLarge(
                f"{where}{path}: the scene expands past {self.limits.max_upload_bytes} bytes, the limit per job"
            )


def _write_member(source: BinaryIO, dest: Path, path: str, counter: _Counter, where: str) -> FileEntry:
    with source:
        return _copy_member(source, dest, path, counter, where)


def _copy_member(source: BinaryIO, dest: Path, path: str, counter: _Counter, where: str) -> FileEntry:
    target = _safe_target(dest, path)
    target.parent.mkdir(parents=True, exist_ok=True)
    digest = hashlib.sha256()
    size = 0
    # O_EXCL: a second member with the same name is an error, never an overwrite.
    fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o644)
    with os.fdopen(fd, "wb") as out:
        first = True
        while chunk := source.read(CHUNK):
            if first:
                check_magic(path, chunk, where)
                first = False
            size += len(chunk)
            counter.add(path, size, len(chunk), where)
            digest.update(chunk)
            out.write(chunk)
        if first:
            check_magic(path, b"", where)
    return FileEntry(path=path, size=size, sha256=digest.hexdigest())


_SCENE_TOPS = ("images", "cams", "gt_depths", "pair.txt", "gt_points.ply")


class _Root:
    """The single top-level folder a scene may be inside (``scan1/images/...``), decided by the first
    file of the archive: a scene file at the top means no folder, anything else names it."""

    def __init__(self) -> None:
        self.decided = False
        self.root: str | None = None

    def strip(self, name: str) -> str:
        if not self.decided:
            self.decided = True
            first = name.split("/", 1)[0]
            if "/" in name and first not in _SCENE_TOPS:
                self.root = first
        if self.root is not None and name.startswith(self.root + "/"):
            return name[len(self.root) + 1 :]
        return name


class _Entries:
    """Counts every entry of an archive (folders and skipped files too) against ``max_files``, and
    the declared bytes against the size and compression-ratio limits, before any data is read."""

    def __init__(self, limits: UploadLimits, archive_bytes: int, where: str) -> None:
        self.limits = limits
        self.archive_bytes = max(archive_bytes, 1)
        self.where = where
        self.count = 0
        self.unpacked = 0
        self.seen: set[str] = set()
        self.root = _Root()

    def entry(self, name: str) -> None:
        self.count += 1
        if self.count > self.limits.max_files:
            raise InvalidUpload(
                f"the archive holds more than {self.limits.max_files} entries (files and folders count alike), "
                "the limit per job"
            )

    def member(self, name: str, size: int, compressed: int | None) -> str:
        """The scene path of a regular member, after every check that needs no data."""
        where = self.where
        path = check_scene_path(self.root.strip(safe_relative_path(name, where)), where)
        if path in self.seen:
            raise InvalidUpload(f"{where}{path!r} appears twice in the archive")
        self.seen.add(path)
        if size > self.limits.max_file_bytes:
            raise PayloadTooLarge(
                f"{where}{path}: {size} bytes, above the limit of {self.limits.max_file_bytes} bytes for one file"
            )
        ratio = self.limits.max_compression_ratio
        if compressed is not None and size > MEMBER_RATIO_FLOOR and size > ratio * max(compressed, 1):
            raise PayloadTooLarge(
                f"{where}{path}: expands from {compressed} to {size} bytes, more than {ratio:g} times "
                "(the compression ratio limit; a scene of images does not compress like that)"
            )
        self.unpacked += size
        if self.unpacked > self.limits.max_upload_bytes:
            raise PayloadTooLarge(
                f"{where}{path}: the archive expands past {self.limits.max_upload_bytes} bytes, the limit per job"
            )
        if self.unpacked > ARCHIVE_RATIO_FLOOR and self.unpacked > ratio * self.archive_bytes:
            raise PayloadTooLarge(
                f"{where}{path}: the archive of {self.archive_bytes} bytes expands past {self.unpacked} bytes, "
                f"more than {ratio:g} times its size (the compression ratio limit)"
            )
        return path


def _refuse_special(name: str, link: bool, regular: bool, where: str) -> None:
    if link:
        raise InvalidUpload(f"{where}{name!r}: links are not allowed in a scene archive")
    if not regular:
        raise InvalidUpload(f"{where}{name!r}: only regular files are allowed in a scene archive")


def _extract_zip(archive: zipfile.ZipFile, dest: Path, entries: _Entries, counter: _Counter) -> list[FileEntry]:
    where = entries.where
    plan = []
    for info in archive.infolist():
        entries.entry(info.filename)
        mode = (info.external_attr >> 16) & 0o170000
        if mode == stat.S_IFLNK:
            raise InvalidUpload(f"{where}{info.filename!r}: symbolic links are not allowed in a scene archive")
        if info.is_dir() or ARCHIVE_JUNK.search(info.filename):
            continue
        _refuse_special(info.filename, False, mode in (0, stat.S_IFREG), where)
        if info.flag_bits & 0x1:
            raise InvalidUpload(f"{where}{info.filename!r}: encrypted archive members are not supported")
        # A zip member never yields more than its declared size (zipfile stops there), so the
        # declared sizes bound what is written.
        plan.append((info, entries.member(info.filename, info.file_size, info.compress_size)))
    if not plan:
        raise InvalidUpload("the archive holds no files")
    return [_write_member(archive.open(info), dest, path, counter, where) for info, path in plan]


def _extract_tar(archive: tarfile.TarFile, dest: Path, entries: _Entries, counter: _Counter) -> list[FileEntry]:
    """One pass over the stream: each header is checked (a tar's sizes are the true lengths of its
    data, so a compressed tar bomb stops at its header), then its data is written."""
    where = entries.where
    written = []
    while (info := archive.next()) is not None:
        entries.entry(info.name)
        archive.members = []  # tarfile keeps every header it read; a stream of headers must not pile up
        if info.isdir() or (info.isreg() and ARCHIVE_JUNK.search(info.name)):
            continue
        _refuse_special(info.name, info.issym() or info.islnk(), info.isreg(), where)
        path = entries.member(info.name, info.size, None)
        source = archive.extractfile(info)
        assert source is not None
        written.append(_write_member(source, dest, path, counter, where))
    if not written:
        raise InvalidUpload("the archive holds no files")
    return written


def extract_archive(archive_path: Path, dest: Path, limits: UploadLimits) -> list[FileEntry]:
    """Extract a zip or tar (plain, gz, bz2, xz) scene archive into ``dest``, reading it once.

    A scene inside one top-level folder (``scan1/images/...``) is moved up to ``dest``. Every entry
    (folders too) counts against the file limit; every name, size and compression ratio is checked
    before that member's data is read; the bytes actually decompressed are counted as they are
    written. ``dest`` is scratch space the caller removes on failure.

    Returns:
        The extracted files with their sizes and SHA-256, in archive order.

    Raises:
        InvalidUpload: not an archive, corrupt, unsafe or unexpected names, links, duplicates,
            too many entries, a file whose content does not match its extension.
        PayloadTooLarge: a member or the archive passes a size or compression-ratio limit.
    """
    where = "archive member "
    dest.mkdir(parents=True, exist_ok=True)
    corrupt = (zipfile.BadZipFile, tarfile.TarError, zlib.error, EOFError, OSError, ValueError, NotImplementedError)
    with open(archive_path, "rb") as raw:
        seekable = raw.seekable() and stat.S_ISREG(os.fstat(raw.fileno()).st_mode)
        kind = "zip" if seekable and zipfile.is_zipfile(raw) else "tar"
        entries = _Entries(limits, os.fstat(raw.fileno()).st_size, where)
        counter = _Counter(limits)
        try:
            if kind == "zip":
                raw.seek(0)
                with zipfile.ZipFile(raw) as archive:
                    return _extract_zip(archive, dest, entries, counter)
            if seekable:
                raw.seek(0)
            try:
                stream = tarfile.open(fileobj=raw, mode="r|*")
            except tarfile.ReadError:
                raise InvalidUpload(
                    "the uploaded scene is not a zip or tar archive (or the archive is corrupt)"
                ) from None
            with stream:
                return _extract_tar(stream, dest, entries, counter)
        except corrupt as exc:
            raise InvalidUpload(f"the {kind} archive is corrupt: {exc}") from exc


@dataclass
class ReceivedForm:
    """The fields of a ``POST /jobs`` multipart body."""

    params: str | None = None
    archive: Path | None = None
    archive_size: int = 0
    archive_sha256: str | None = None
    filename: str | None = None


class _FormState:
    """What the multipart parser's callbacks have seen: the current part's headers and field, the
    ``params`` text, and the scene bytes parsed but not written yet.

    The callbacks are synchronous (the parser calls them inside ``write``); the file writes are not:
    :meth:`flush`, awaited after each chunk, writes what they collected.
    """

    def __init__(self, form: ReceivedForm, archive_path: Path, max_archive_bytes: int) -> None:
        self.form = form
        self.archive_path = archive_path
        self.max_archive_bytes = max_archive_bytes
        self.headers: dict[bytes, bytes] = {}
        self.field: str | None = None
        self.header_name = b""
        self.header_value = b""
        self.params = bytearray()
        self.digest = hashlib.sha256()
        self.pending: list[bytes] = []
        self.archive_ended = False
        self._opened = False
        self._out: anyio.AsyncFile[bytes] | None = None

    def callbacks(self) -> dict[str, Callable[..., None]]:
        return {
            "on_header_field": self.on_header_field,
            "on_header_value": self.on_header_value,
            "on_header_end": self.on_header_end,
            "on_headers_finished": self.on_headers_finished,
            "on_part_data": self.on_part_data,
            "on_part_end": self.on_part_end,
        }

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self.header_name += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self.header_value += data[start:end]

    def on_header_end(self) -> None:
        self.headers[self.header_name.lower()] = self.header_value
        self.header_name, self.header_value = b"", b""

    def on_headers_finished(self) -> None:
        _, disposition = parse_options_header(self.headers.get(b"content-disposition", b""))
        name = disposition.get(b"name", b"").decode("utf-8", "replace")
        if name == "params":
            if self.form.params is not None:
                raise InvalidRequest("the form field 'params' appears twice")
        elif name == "scene":
            if self.form.archive is not None:
                raise InvalidRequest("the form field 'scene' appears twice; send one archive per job")
            self.form.archive = self.archive_path
            self.form.filename = disposition.get(b"filename", b"").decode("utf-8", "replace") or None
        else:
            raise InvalidRequest(
                f"unexpected form field {name!r}: a job takes 'scene' (the archive) and 'params' (JSON)"
            )
        self.field = name

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        chunk = data[start:end]
        if self.field == "params":
            self.params.extend(chunk)
            if len(self.params) > MAX_PARAMS_BYTES:
                raise InvalidRequest(f"the 'params' field is longer than {MAX_PARAMS_BYTES} bytes")
            return
        self.form.archive_size += len(chunk)
        if self.form.archive_size > self.max_archive_bytes:
            raise PayloadTooLarge(
                f"the scene archive is larger than {self.max_archive_bytes} bytes, the limit per job; "
                "upload large scenes file by file (PUT /jobs/{id}/files/{path})"
            )
        self.digest.update(chunk)
        self.pending.append(chunk)

    def on_part_end(self) -> None:
        if self.field == "params":
            try:
                self.form.params = self.params.decode("utf-8")
            except UnicodeDecodeError as exc:
                raise InvalidRequest(f"the 'params' field is not UTF-8 text ({exc})") from None
        elif self.field == "scene":
            self.archive_ended = True
        self.headers, self.field = {}, None

    async def flush(self) -> None:
        """Open the archive file once the scene part began, write the bytes collected, close it at
        the part's end."""
        if self.form.archive is None:
            return
        if not self._opened:
            self._opened = True
            await anyio.Path(self.archive_path.parent).mkdir(parents=True, exist_ok=True)
            self._out = await anyio.open_file(self.archive_path, "wb")
        if self._out is None:
            return
        if self.pending:
            data = b"".join(self.pending)
            self.pending.clear()
            await self._out.write(data)
        if self.archive_ended:
            await self.close()

    async def close(self) -> None:
        if self._out is not None:
            out, self._out = self._out, None
            await out.aclose()


async def receive_form(
    content_type: str, stream: AsyncIterator[bytes], archive_path: Path, max_archive_bytes: int
) -> ReceivedForm:
    """Parse a multipart body as it arrives: the ``params`` field (JSON text) and the ``scene``
    file (streamed to ``archive_path``, hashed and counted on the way).

    Raises:
        InvalidRequest: not multipart, malformed, or an unexpected field.
        PayloadTooLarge: the archive passes ``max_archive_bytes``.
    """
    mime, options = parse_options_header(content_type)
    if mime != b"multipart/form-data" or b"boundary" not in options:
        raise InvalidRequest(f"expected a multipart/form-data body with a boundary, got content type {content_type!r}")
    form = ReceivedForm()
    state = _FormState(form, archive_path, max_archive_bytes)
    parser = MultipartParser(options[b"boundary"], state.callbacks())
    try:
        async for chunk in stream:
            parser.write(chunk)
            await state.flush()
        parser.finalize()
        await state.flush()
    except FormParserError as exc:
        raise InvalidRequest(f"malformed multipart body: {exc}") from None
    finally:
        await state.close()
    if form.archive is not None:
        form.archive_sha256 = state.digest.hexdigest()
    return form


def parse_params_json(text: str | None) -> dict[str, object]:
    """The JSON object of a ``params`` form field ({} when absent).

    Raises:
        InvalidRequest: not JSON, or not an object.
    """
    if text is None or not text.strip():
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InvalidRequest(
            f"the 'params' field is not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}"
        ) from None
    except RecursionError:
        raise InvalidRequest("the 'params' field is nested too deeply to be job parameters") from None
    except ValueError as exc:  # Python reads integers of at most 4300 digits
        what = "a number of more than 4300 digits" if "digits" in str(exc) else f"a value that cannot be read ({exc})"
        raise InvalidRequest(f"the 'params' field holds {what}; no job parameter takes that") from None
    if not isinstance(value, dict):
        raise InvalidRequest(f"the 'params' field must be a JSON object, got {type(value).__name__}")
    return value


async def receive_file(stream: AsyncIterator[bytes], target: Path, path: str, max_bytes: int) -> tuple[int, str]:
    """Stream one uploaded file to ``target``; returns its size and SHA-256.

    Raises:
        PayloadTooLarge: more than ``max_bytes``.
        InvalidUpload: content that does not match the file's extension.
    """
    await anyio.Path(target.parent).mkdir(parents=True, exist_ok=True)
    digest = hashlib.sha256()
    size = 0
    head = b""
    async with await anyio.open_file(target, "wb") as out:
        async for chunk in stream:
            if len(head) < len(MAGIC_HEAD):
                head += chunk[: len(MAGIC_HEAD) - len(head)]
                if len(head) == len(MAGIC_HEAD):
                    check_magic(path, head)
            size += len(chunk)
            if size > max_bytes:
                raise PayloadTooLarge(f"{path}: larger than {max_bytes} bytes, the limit for one file")
            digest.update(chunk)
            await out.write(chunk)
    if len(head) < len(MAGIC_HEAD):
        check_magic(path, head)
    return size, digest.hexdigest()
