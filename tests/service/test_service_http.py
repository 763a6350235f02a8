"""HTTP framing against a real uvicorn server (the TestClient sends whole bodies at once): a
client that stops sending its body is answered 408 within the body timeout, and a request with
both Content-Length and Transfer-Encoding is refused with 400."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import uvicorn
from svc_helpers import FakeQueue, make_settings

from service.api.app import create_app
from service.context import build_services

BUDGET = 60.0
"""Seconds a test waits for an answer (the server answers after 1 s; the budget is for a loaded machine)."""


@pytest.fixture
def server(tmp_path: Path) -> Iterator[tuple[str, int]]:
    settings = make_settings(tmp_path, body_timeout_seconds=1.0)
    services = build_services(settings, queue=FakeQueue())
    config = uvicorn.Config(create_app(services=services, maintenance=False), host="127.0.0.1", port=0, log_config=None)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + BUDGET
    while not server.started:
        assert time.monotonic() < deadline and thread.is_alive(), "the server did not start"
        time.sleep(0.02)
    port = server.servers[0].sockets[0].getsockname()[1]
    yield "127.0.0.1", port
    server.should_exit = True
    thread.join(timeout=BUDGET)
    services.close()


def _exchange(address: tuple[str, int], request: bytes) -> bytes:
    """Send ``request`` and read until the server closes or a full answer arrived."""
    with socket.create_connection(address, timeout=BUDGET) as conn:
        conn.sendall(request)
        answer = b""
        while b"\r\n\r\n" not in answer or not answer.rstrip().endswith(b"}"):
            chunk = conn.recv(65536)
            if not chunk:
                break
            answer += chunk
    return answer


def test_a_body_that_stops_arriving_gets_408(server: tuple[str, int]) -> None:
    request = (
        b'POST /jobs HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 1000\r\n\r\n{"params": {}'
    )
    answer = _exchange(server, request)
    assert answer.startswith(b"HTTP/1.1 408"), answer[:200]
    assert b"no byte of the request body arrived for 1 s after 13 bytes" in answer


def test_content_length_with_chunked_is_refused(server: tuple[str, int]) -> None:
    request = (
        b"POST /jobs HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 4\r\n"
        b"Transfer-Encoding: chunked\r\n\r\n2\r\n{}\r\n0\r\n\r\n"
    )
    answer = _exchange(server, request)
    assert answer.startswith(b"HTTP/1.1 400"), answer[:200]
    assert b"both Content-Length and Transfer-Encoding" in answer


def test_a_whole_body_is_still_served(server: tuple[str, int]) -> None:
    request = b"POST /jobs HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 2\r\n\r\n{}"
    answer = _exchange(server, request)
    assert answer.startswith(b"HTTP/1.1 201"), answer[:200]
