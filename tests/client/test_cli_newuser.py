"""What a new user tripped on in the client (issue 11): an unreachable server fails fast, ``--json``
errors are JSON, no progress bar before a validation error, and help text that reads right."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
from typer.testing import CliRunner

from nr2_cli.app import build_app, wants_json
from nr2_client.retry import RetryPolicy, gives_up

NR2 = str(Path(sys.executable).parent / "nr2")
COMMANDS = [
    ["submit"], ["status"], ["wait"], ["download"], ["cancel"], ["list"], ["reconstruct"], ["serve"], ["worker"],
    ["keys", "create"], ["keys", "adopt"], ["keys", "revoke"], ["import", "middlebury"], ["import", "strecha"],
    ["import", "colmap"],
]  # fmt: skip


def _nr2(*args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("NR2_")} | {"COLUMNS": "200"}
    return subprocess.run([NR2, *args], capture_output=True, text=True, env=env, timeout=600)


def test_a_refused_connection_gives_up_after_two_tries() -> None:
    policy = RetryPolicy()
    refused = httpx.ConnectError("Connection refused")
    broken = httpx.ReadError("connection reset")
    assert [gives_up(policy, n, refused) for n in (1, 2)] == [False, True]
    assert [gives_up(policy, n, broken) for n in range(1, policy.attempts + 1)] == [False] * 5 + [True]


def test_unreachable_server_is_a_json_error_with_json() -> None:
    done = _nr2("status", "0" * 32, "--server", "http://127.0.0.1:1", "--json")
    assert done.returncode == 30, done.stderr
    error = json.loads(done.stdout)["error"]
    assert error["kind"] == "server unreachable" and error["exit_code"] == 30
    assert "after 2 tries" in error["message"] and "127.0.0.1:1" in error["message"]
    plain = _nr2("status", "0" * 32, "--server", "http://127.0.0.1:1")
    assert plain.returncode == 30 and plain.stdout == "" and "error (server unreachable)" in plain.stderr


def test_usage_errors_are_json_with_json() -> None:
    done = _nr2("submit", "/nonexistent/scene", "--param", "nope", "--json")
    assert done.returncode == 2
    assert json.loads(done.stdout)["error"]["kind"] == "usage"
    assert wants_json(["submit", "--json"]) and not wants_json(["submit", "--", "--json"])


def test_no_progress_bar_before_a_validation_error(live_server, scene: Path) -> None:
    (scene / "pair.txt").write_text("3\n0\n1 1 1.0\n")
    res = CliRunner().invoke(build_app(), ["submit", str(scene), "--server", live_server.url])
    assert res.exit_code != 0 and "pair.txt" in str(res.exception)
    assert "upload" not in res.stderr, res.stderr


@pytest.mark.parametrize("command", COMMANDS, ids=[" ".join(c) for c in COMMANDS])
def test_help_text_reads_right(command: list[str]) -> None:
    res = CliRunner().invoke(build_app(command[0]), [*command, "--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    text = res.stdout
    assert "<bool>" not in text, "a flag shows a value placeholder"
    assert "{" not in text and "}" not in text.replace("{id:08d}", ""), "braces in the help"
    assert not re.search(r"\S [.,](\s|$)", text, re.MULTILINE), "a stray space before punctuation"
    assert "<float,float>" not in text and "float..." not in text


def test_depth_range_help_shows_the_form_that_works() -> None:
    res = CliRunner().invoke(build_app("import"), ["import", "middlebury", "--help"], env={"COLUMNS": "200"})
    assert "--depth-range" in res.stdout and "MIN MAX" in res.stdout and "--depth-range 4 15" in res.stdout
