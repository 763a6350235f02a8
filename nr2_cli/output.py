"""The one output module of the CLI: data to stdout, diagnostics to stderr."""

from __future__ import annotations

import json
import sys
from typing import Any

from rich.console import Console

stdout = Console(soft_wrap=True)
stderr = Console(stderr=True, soft_wrap=True)


def emit_json(data: Any) -> None:
    """Write ``data`` as JSON to stdout (for ``--json``)."""
    sys.stdout.write(json.dumps(data, indent=2, default=str) + "\n")
    sys.stdout.flush()


def info(message: str) -> None:
    """A diagnostic line on stderr."""
    stderr.print(message, highlight=False)


def result(message: str) -> None:
    """A line of data on stdout."""
    stdout.print(message, highlight=False)
