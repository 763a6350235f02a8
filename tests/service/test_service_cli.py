"""``nr2 keys``, ``nr2 serve`` and ``nr2 worker`` through the CLI runner."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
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
