"""Where the server is and how to talk to it: from arguments, then the environment, then defaults.

Environment: ``NR2_SERVER`` (the API's base URL, default ``http://127.0.0.1:8000``, what ``nr2 serve``
listens on) and ``NR2_API_KEY`` (sent as ``X-API-Key``; a local server without keys needs none).
``NR2_CLIENT_STATE_DIR`` moves the folder where interrupted uploads are remembered (default
``$XDG_CACHE_HOME/nr2/uploads``, i.e. ``~/.cache/nr2/uploads``); ``NR2_CLIENT_RETRIES`` sets how
many times a request is tried in all (default 6).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

from mvs.errors import ConfigError
from nr2_client.retry import RetryPolicy

DEFAULT_SERVER = "http://127.0.0.1:8000"
SERVER_ENV = "NR2_SERVER"
API_KEY_ENV = "NR2_API_KEY"
STATE_DIR_ENV = "NR2_CLIENT_STATE_DIR"
RETRIES_ENV = "NR2_CLIENT_RETRIES"


def default_state_dir() -> Path:
    """``$NR2_CLIENT_STATE_DIR``, else ``$XDG_CACHE_HOME/nr2/uploads`` (``~/.cache/nr2/uploads``)."""
    if os.environ.get(STATE_DIR_ENV):
        return Path(os.environ[STATE_DIR_ENV])
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache) / "nr2" / "uploads"


def check_server_url(url: str) -> str:
    """The URL without a trailing slash.

    Raises:
        ConfigError: not an http(s) URL with a host.
    """
    parts = urlsplit(url.strip())
    if parts.scheme not in ("http", "https") or not parts.netloc:
        raise ConfigError(
            f"server URL must look like http://HOST:PORT or https://HOST, got {url!r} (from --server or {SERVER_ENV})"
        )
    return url.strip().rstrip("/")


@dataclass(frozen=True)
class ClientConfig:
    """Everything a client needs to reach one server.

    Attributes:
        server: base URL of the API, e.g. ``http://127.0.0.1:8000``.
        api_key: the key sent as ``X-API-Key`` (None: send none).
        timeout_seconds: read/write timeout of one request.
        connect_timeout_seconds: time to establish a connection.
        retry: what is retried and how long to wait.
        state_dir: where interrupted uploads are remembered.
    """

    server: str = DEFAULT_SERVER
    api_key: str | None = None
    timeout_seconds: float = 120.0
    connect_timeout_seconds: float = 5.0
    retry: RetryPolicy = field(default_factory=RetryPolicy)
    state_dir: Path = field(default_factory=default_state_dir)

    def __post_init__(self) -> None:
        object.__setattr__(self, "server", check_server_url(self.server))
        if self.api_key is not None and not self.api_key.strip():
            object.__setattr__(self, "api_key", None)

    @classmethod
    def resolve(cls, server: str | None = None, api_key: str | None = None, **kwargs: object) -> ClientConfig:
        """Arguments first, then ``NR2_SERVER`` / ``NR2_API_KEY`` / ``NR2_CLIENT_RETRIES``, then the defaults.

        Raises:
            ConfigError: a bad URL or retry count.
        """
        retries = os.environ.get(RETRIES_ENV)
        if retries is not None and "retry" not in kwargs:
            if not retries.strip().isdigit() or int(retries) < 1:
                raise ConfigError(f"{RETRIES_ENV} must be a whole number >= 1, got {retries!r}")
            kwargs["retry"] = RetryPolicy(attempts=int(retries))
        return cls(
            server=server or os.environ.get(SERVER_ENV) or DEFAULT_SERVER,
            api_key=api_key or os.environ.get(API_KEY_ENV) or None,
            **kwargs,  # type: ignore[arg-type]
        )
