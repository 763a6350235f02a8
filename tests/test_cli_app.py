"""The entry point: lazy command loading, exit codes, escaped messages."""

from __future__ import annotations

import subprocess
import sys

from nr2_cli.app import COMMANDS, invoked_command


def _nr2(*args: str) -> subprocess.CompletedProcess:
    code = "import sys; from nr2_cli.app import main; sys.argv = ['nr2', *sys.argv[1:]]; main()"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=120)


def test_invoked_command_skips_options() -> None:
    assert invoked_command(["--debug", "status", "abc"]) == "status"
    assert invoked_command(["--help"]) is None


def test_client_commands_do_not_import_torch() -> None:
    code = (
        "import sys; from nr2_cli.app import build_app; build_app('status'); "
        "print('torch' in sys.modules, 'open3d' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120).stdout
    assert out.split() == ["False", "False"]


def test_every_command_is_listed_once() -> None:
    names = [n for group in COMMANDS.values() for n in group]
    assert len(names) == len(set(names))
    res = _nr2("--help")
    assert res.returncode == 0
    for name in names:
        assert name in res.stdout


def test_usage_errors_exit_2_and_engine_errors_name_the_problem(tmp_path) -> None:
    res = _nr2("synth", str(tmp_path / "x"), "--size", "12")
    assert res.returncode == 2 and "WIDTHxHEIGHT" in res.stderr
    res = _nr2("reconstruct", str(tmp_path / "missing"), "--out", str(tmp_path / "o"))
    assert res.returncode == 3, res.stderr
    assert "missing" in res.stderr and "[" not in res.stderr.split("error")[0]
