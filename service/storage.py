"""Object storage for inputs and artifacts, through obstore: a local directory by default, any
S3-compatible store by URL, memory for tests.

Keys are fixed per job, so writing one twice is harmless (each put replaces the object whole:
obstore writes local files through a temporary file and a rename, S3 objects in one request)::

    jobs/{job_id}/input/{path in the scene}       e.g. jobs/ab12.../input/images/00000000.jpg
    jobs/{job_id}/output/{name}                   e.g. jobs/ab12.../output/depths/00000000.pfm
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import AsyncIterator
from datetime import timedelta
from pathlib import Path
from urllib.parse import urlparse

import obstore
from obstore.exceptions import BaseError as ObstoreError
from obstore.exceptions import NotFoundError
from obstore.store import LocalStore, MemoryStore, S3Store

from service.errors import ServiceConfigError, StorageError
from service.settings import Settings

NOT_FOUND = (NotFoundError, FileNotFoundError)
"""obstore raises the builtin FileNotFoundError for a missing object on some stores."""
ERRORS = (ObstoreError, OSError)

CHUNK = 1024 * 1024
PROBE_KEY = ".nr2-readiness-probe"


def job_prefix(job_id: str) -> str:
    return f"jobs/{job_id}/"


def input_prefix(job_id: str) -> str:
    return f"jobs/{job_id}/input/"


def input_key(job_id: str, path: str) -> str:
    return f"jobs/{job_id}/input/{path}"


def pending_key(job_id: str, upload_id: str) -> str:
    """Where an uploaded file waits until the job store accepts it (then it is moved to its input key)."""
    return f"jobs/{job_id}/pending/{upload_id}"


def output_key(job_id: str, name: str) -> str:
    return f"jobs/{job_id}/output/{name}"


def sha256_file(path: Path) -> tuple[int, str]:
    """(size in bytes, hex SHA-256) of a file, read in chunks."""
    digest = hashlib.sha256()
    size = 0
    with open(path, "rb") as f:
        while chunk := f.read(CHUNK):
            digest.update(chunk)
            size += len(chunk)
    return size, digest.hexdigest()


class ObjectNotFound(StorageError):
    status = 404
    slug = "not-found"
    title = "Not found"


class ObjectStorage:
    """One object store and the few operations the service needs."""

    def __init__(self, store: LocalStore | MemoryStore | S3Store, url: str, signer: S3Store | None = None) -> None:
        self.store = store
        self.url = url
        self.signer = signer if signer is not None else store if isinstance(store, S3Store) else None

    @classmethod
    def from_settings(cls, settings: Settings) -> ObjectStorage:
        """The store named by ``storage_url`` (created for a local directory).

        Raises:
            ServiceConfigError: an unsupported or malformed URL.
        """
        url = settings.resolved_storage_url
        scheme = urlparse(url).scheme
        try:
            if scheme == "file":
                path = Path(urlparse(url).path)
                path.mkdir(parents=True, exist_ok=True)
                return cls(LocalStore(path, automatic_cleanup=True), url)
            if scheme == "memory":
                return cls(MemoryStore(), url)
            if scheme in ("s3", "s3a"):
                config: dict[str, object] = {"region": settings.s3_region}
                if settings.s3_endpoint:
                    config["endpoint"] = settings.s3_endpoint
                client = {"allow_http": True} if settings.s3_allow_http else None
                store = S3Store.from_url(url, config=config, client_options=client)
                signer = None
                if settings.s3_public_endpoint:
                    # Presigned URLs carry the host they were signed for: sign with the public one.
                    public = config | {"endpoint": settings.s3_public_endpoint}
                    signer = S3Store.from_url(url, config=public, client_options=client)
                return cls(store, url, signer)
        except ERRORS as exc:
            raise ServiceConfigError(f"storage_url {url!r}: {exc}") from exc
        raise ServiceConfigError(
            f"storage_url {url!r}: unsupported scheme {scheme!r} (expected file://, s3:// or memory://)"
        )

    @property
    def can_presign(self) -> bool:
        return self.signer is not None

    def _fail(self, key: str, exc: Exception) -> StorageError:
        if isinstance(exc, NOT_FOUND):
            return ObjectNotFound(f"{key}: no such object in the storage")
        return StorageError(f"{key}: object storage error ({type(exc).__name__}: {exc})")

    def put_file(self, key: str, path: Path) -> tuple[int, str]:
        """Store a local file; returns its size and SHA-256."""
        size, digest = sha256_file(path)
        try:
            obstore.put(self.store, key, path)
        except ERRORS as exc:
            raise self._fail(key, exc) from exc
        return size, digest

    def put_bytes(self, key: str, data: bytes) -> tuple[int, str]:
        try:
            obstore.put(self.store, key, data)
        except ERRORS as exc:
            raise self._fail(key, exc) from exc
        return len(data), hashlib.sha256(data).hexdigest()

    def get_bytes(self, key: str) -> bytes:
        try:
            return bytes(obstore.get(self.store, key).bytes())
        except ERRORS as exc:
            raise self._fail(key, exc) from exc

    def download(self, key: str, path: Path) -> tuple[int, str]:
        """Copy an object into a local file (atomically: a temporary file, then a rename)."""
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".part")
        digest = hashlib.sha256()
        size = 0
        try:
            result = obstore.get(self.store, key)
            with open(tmp, "wb") as f:
                for chunk in result.stream(min_chunk_size=CHUNK):
                    f.write(chunk)
                    digest.update(chunk)
                    size += len(chunk)
        except ERRORS as exc:
            tmp.unlink(missing_ok=True)
            raise self._fail(key, exc) from exc
        os.replace(tmp, path)
        return size, digest.hexdigest()

    def size(self, key: str) -> int:
        try:
            return int(obstore.head(self.store, key)["size"])
        except ERRORS as exc:
            raise self._fail(key, exc) from exc

    def exists(self, key: str) -> bool:
        try:
            obstore.head(self.store, key)
        except NOT_FOUND:
            return False
        except ERRORS as exc:
            raise self._fail(key, exc) from exc
        return True

    async def stream(self, key: str, start: int, end: int) -> AsyncIterator[bytes]:
        """Bytes ``start`` to ``end`` (exclusive) of an object, in chunks."""
        if end <= start:
            return
        try:
            result = await obstore.get_async(self.store, key, options={"range": (start, end)})
            async for chunk in result.stream(min_chunk_size=CHUNK):
                yield bytes(chunk)
        except ERRORS as exc:
            raise self._fail(key, exc) from exc

    def list(self, prefix: str) -> list[str]:
        try:
            return [meta["path"] for batch in obstore.list(self.store, prefix=prefix) for meta in batch]
        except ERRORS as exc:
            raise self._fail(prefix, exc) from exc

    def list_job_ids(self) -> list[str]:
        """Job ids that have objects in the storage (to find orphans)."""
        try:
            listing = obstore.list_with_delimiter(self.store, prefix="jobs/")
        except ERRORS as exc:
            raise self._fail("jobs/", exc) from exc
        return [p.rstrip("/").split("/")[-1] for p in listing["common_prefixes"]]

    def delete_prefix(self, prefix: str) -> int:
        """Delete every object under ``prefix``; returns how many."""
        if not prefix.endswith("/"):
            raise ValueError(f"a prefix to delete must end with '/', got {prefix!r}")
        keys = self.list(prefix)
        try:
            for start in range(0, len(keys), 500):
                obstore.delete(self.store, keys[start : start + 500])
        except NOT_FOUND:
            pass
        except ERRORS as exc:
            raise self._fail(prefix, exc) from exc
        return len(keys)

    def move(self, source: str, target: str) -> None:
        """Rename an object, replacing ``target`` (a server-side copy and delete on S3)."""
        try:
            obstore.rename(self.store, source, target, overwrite=True)
        except ERRORS as exc:
            raise self._fail(source, exc) from exc

    def delete(self, key: str) -> None:
        try:
            obstore.delete(self.store, key)
        except NOT_FOUND:
            pass
        except ERRORS as exc:
            raise self._fail(key, exc) from exc

    def presign(self, key: str, expires_seconds: int) -> str | None:
        """A presigned GET URL on a cloud store; None where the store cannot sign (local, memory)."""
        if self.signer is None:
            return None
        try:
            return obstore.sign(self.signer, "GET", key, timedelta(seconds=expires_seconds))
        except ERRORS as exc:
            raise self._fail(key, exc) from exc

    def ping(self) -> None:
        """Raise unless the store answers (a missing probe object is an answer)."""
        try:
            obstore.head(self.store, PROBE_KEY)
        except NOT_FOUND:
            return
        except ERRORS as exc:
            raise self._fail(PROBE_KEY, exc) from exc
