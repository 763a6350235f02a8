"""``nr2 keys``, ``nr2 serve`` and ``nr2 worker`` through the CLI runner."""

from __future__ import annotations

import ipaddress
import json
import struct
from pathlib import Path

import httpx
import pytest
from svc_stack import VENV_BIN, WAIT_BUDGET, Process, free_port, http_ready, process_env, wait_for
from typer.testing import CliRunner

from nr2_cli.app import build_app
from service.settings import get_settings


@pytest.fixture
def env(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> dict[str, str]:
    for name in ("NR2_DATABASE_URL", "NR2_STORAGE_URL", "NR2_QUEUE", "NR2_PORT"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("NR2_DATA_DIR", str(tmp_path / "data"))
    get_settings.cache_clear()
    yield {"NR2_DATA_DIR": str(tmp_path / "data")}
    get_settings.cache_clear()


def run(*args: str):
    return CliRunner().invoke(build_app(), list(args), catch_exceptions=False)


def test_keys_create_list_revoke(env: dict[str, str]) -> None:
    created = run("keys", "create", "ci-bot", "--json")
    assert created.exit_code == 0, created.output
    key = json.loads(created.stdout)
    assert key["name"] == "ci-bot" and key["key"].startswith(f"nr2_{key['id']}_")
    listed = json.loads(run("keys", "list", "--json").stdout)
    assert [k["id"] for k in listed] == [key["id"]] and "key" not in listed[0]
    revoked = json.loads(run("keys", "revoke", key["id"], "--json").stdout)
    assert revoked["revoked_at"] is not None
    plain = run("keys", "list")
    assert "revoked" in plain.stdout and key["key"] not in plain.stdout


def test_revoking_an_unknown_key_is_a_clear_error(env: dict[str, str]) -> None:
    from service.errors import NotFound

    with pytest.raises(NotFound, match="API key 'nope' not found"):
        run("keys", "revoke", "nope")


def test_bad_settings_name_the_variable(env: dict[str, str], monkeypatch: pytest.MonkeyPatch) -> None:
    from nr2_cli.commands.serve import load_settings
    from service.errors import ServiceConfigError

    monkeypatch.setenv("NR2_PORT", "99999")
    get_settings.cache_clear()
    with pytest.raises(ServiceConfigError, match="NR2_PORT: Input should be less than or equal to 65535"):
        load_settings()


def test_commands_are_registered(env: dict[str, str]) -> None:
    for command in ("serve", "worker", "keys"):
        result = run(command, "--help")
        assert result.exit_code == 0 and "Usage" in result.stdout


def listening_addresses(port: int) -> set[str]:
    """IPv4 addresses with a socket listening on ``port`` (from the kernel's table)."""
    found = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        address, hex_port = local.split(":")
        if state == "0A" and int(hex_port, 16) == port:  # 0A: LISTEN
            found.add(str(ipaddress.IPv4Address(struct.unpack("<I", bytes.fromhex(address))[0])))
    return found


@pytest.mark.skipif(not Path("/proc/net/tcp").is_file(), reason="needs Linux's /proc/net/tcp")
def test_serve_binds_localhost_and_is_open_until_a_key_exists(
    env: dict[str, str], tmp_path: Path, tiny_checkpoint: Path
) -> None:
    port = free_port()
    server_env = process_env(env | {"NR2_PORT": str(port), "NR2_CHECKPOINT": str(tiny_checkpoint)})
    server = Process("serve", [str(VENV_BIN / "nr2"), "serve"], server_env, tmp_path)
    base = f"http://127.0.0.1:{port}"
    try:
        wait_for(lambda: http_ready(f"{base}/healthz"), WAIT_BUDGET, "nr2 serve to answer", 0.2, (server,))
        assert listening_addresses(port) == {"127.0.0.1"}, "the embedded default must bind localhost only"
        assert f"nr2 API on http://127.0.0.1:{port} (queue inprocess)" in server.log()
        assert "warning" not in server.log()
        assert httpx.post(f"{base}/jobs", json={}).status_code == 201  # no key needed yet
        secret = json.loads(run("keys", "create", "ci", "--json").stdout)["key"]  # same data dir
        refused = httpx.get(f"{base}/jobs")
        assert refused.status_code == 401 and "requires an API key" in refused.json()["detail"]
        assert httpx.get(f"{base}/jobs", headers={"X-API-Key": secret}).json()["total"] == 0
    finally:
        server.stop()
