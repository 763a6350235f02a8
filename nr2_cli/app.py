"""The ``nr2`` entry point. Each command family lives in ``nr2_cli.commands.<name>``."""

from __future__ import annotations

import importlib
import sys

import typer

from nr2_cli.errors import classify
from nr2_cli.output import info

# Command modules, each defining register(app: typer.Typer). Add new families here.
COMMAND_MODULES = [
    "nr2_cli.commands.reconstruct",
    "nr2_cli.commands.train",
    "nr2_cli.commands.importers",
    "nr2_cli.commands.client",
    "nr2_cli.commands.evaluate",
    "nr2_cli.commands.fuse",
    "nr2_cli.commands.synth",
    "nr2_cli.commands.serve",
]

app = typer.Typer(
    name="nr2",
    help="nr2: multi-view depth estimation with NR2-Net (engine, service and client).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)

_state = {"debug": False}


@app.callback()
def _root(debug: bool = typer.Option(False, "--debug", help="Show tracebacks on errors.")) -> None:
    _state["debug"] = debug


def build_app() -> typer.Typer:
    """Register every command module on the app (idempotent)."""
    if not getattr(app, "_nr2_registered", False):
        for name in COMMAND_MODULES:
            importlib.import_module(name).register(app)
        app._nr2_registered = True  # type: ignore[attr-defined]
    return app


def main() -> None:
    """Console entry point: run the app, mapping known errors to one line and an exit code."""
    build_app()
    try:
        app(standalone_mode=False)
    except SystemExit:
        raise
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except Exception as exc:  # noqa: BLE001 - the one place that turns errors into exit codes
        import click

        if isinstance(exc, click.exceptions.Abort):
            info("aborted")
            sys.exit(130)
        if isinstance(exc, click.ClickException):
            exc.show()
            sys.exit(exc.exit_code)
        known = classify(exc)
        if _state["debug"] or known is None:
            if known is None and not _state["debug"]:
                info(f"error: {type(exc).__name__}: {exc} (run with --debug for a traceback)")
                sys.exit(1)
            raise
        code, label = known
        info(f"error ({label}): {exc}")
        sys.exit(code)
