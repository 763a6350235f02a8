"""The ``nr2`` entry point. Each command family lives in ``nr2_cli.commands.<name>``.

Command modules are imported only when needed: ``nr2 status`` does not pay for importing torch.
``COMMANDS`` maps each module to the top-level command names it registers.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Sequence

import click
import typer
from rich.markup import escape
from typer._click.exceptions import ClickException as TyperClickException

from nr2_cli import help_text
from nr2_cli.errors import classify
from nr2_cli.output import emit_json, info

help_text.install()

# Command modules, each defining register(app: typer.Typer), with the command names they add.
COMMANDS: dict[str, tuple[str, ...]] = {
    "nr2_cli.commands.reconstruct": ("reconstruct",),
    "nr2_cli.commands.fuse": ("fuse",),
    "nr2_cli.commands.synth": ("synth",),
    "nr2_cli.commands.train": ("train",),
    "nr2_cli.commands.evaluate": ("evaluate",),
    "nr2_cli.commands.importers": ("import",),
    "nr2_cli.commands.serve": ("serve", "worker", "keys"),
    "nr2_cli.commands.client": ("submit", "status", "wait", "download", "cancel", "list"),
}

app = typer.Typer(
    name="nr2",
    help="nr2: multi-view depth estimation with NR2-Net (engine, service and client).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)

_state = {"debug": False}
_registered: set[str] = set()


@app.callback()
def _root(debug: bool = typer.Option(False, "--debug", help="Show tracebacks on errors.")) -> None:
    _state["debug"] = debug


def build_app(command: str | None = None) -> typer.Typer:
    """Register the command modules on the app: only the one providing ``command`` if it is known, else all."""
    modules = [m for m, names in COMMANDS.items() if command in names] or list(COMMANDS)
    for name in modules:
        if name not in _registered:
            importlib.import_module(name).register(app)
            _registered.add(name)
    return app


def invoked_command(argv: Sequence[str]) -> str | None:
    """The first argument that is not an option (the sub-command), if any."""
    return next((a for a in argv if not a.startswith("-")), None)


def main() -> None:
    """Console entry point: run the app, mapping known errors to one line and an exit code."""
    build_app(invoked_command(sys.argv[1:]))
    try:
        app(standalone_mode=False)
    except SystemExit:
        raise
    except (typer.Exit, click.exceptions.Exit) as exc:
        sys.exit(exc.exit_code)
    except (typer.Abort, click.exceptions.Abort):
        info("aborted")
        sys.exit(130)
    except (TyperClickException, click.ClickException) as exc:  # typer 0.29 carries its own copy of click
        if wants_json(sys.argv[1:]):
            _json_error("usage", exc.format_message(), exc.exit_code)
        exc.show()
        sys.exit(exc.exit_code)
    except Exception as exc:  # noqa: BLE001 - the one place that turns errors into exit codes
        known = classify(exc)
        if _state["debug"]:
            raise
        code, label = known if known is not None else (1, "unexpected error")
        if wants_json(sys.argv[1:]):
            _json_error(label, str(exc), code, None if known is not None else type(exc).__name__)
        if known is None:
            info(f"error: {type(exc).__name__}: {escape(str(exc))} (run with --debug for a traceback)")
            sys.exit(1)
        info(f"error ({label}): {escape(str(exc))}")
        sys.exit(code)


def wants_json(argv: Sequence[str]) -> bool:
    """``--json`` was given: errors are then printed as JSON on stdout, like results."""
    return "--json" in argv[: argv.index("--")] if "--" in argv else "--json" in argv


def _json_error(kind: str, message: str, code: int, exception: str | None = None) -> None:
    """``{"error": {"kind", "message", "exit_code"}}`` on stdout, then exit with ``code``."""
    body: dict[str, object] = {"kind": kind, "message": message, "exit_code": code}
    if exception is not None:
        body["exception"] = exception
    emit_json({"error": body})
    sys.exit(code)
