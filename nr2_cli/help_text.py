"""Help text the way command-line users read it, where typer 0.29 renders it otherwise: flags
without a value placeholder (``--wait``, not ``--wait <bool>``), and arguments in the usage line in
capitals (``nr2 submit [OPTIONS] SCENE``, not ``{scene}``, which reads like a shell brace or a
template). Installed once by ``nr2_cli.app``."""

from __future__ import annotations

from typing import Any

from typer import core

_installed = False


def _argument_usage(self: core.TyperArgument) -> str:
    name = (self.metavar or self.name or "").upper()
    if not self.required:
        name = f"[{name}]"
    return name + ("..." if self.nargs != 1 else "")


def install() -> None:
    """Patch typer's help rendering (idempotent)."""
    global _installed
    if _installed:
        return
    _installed = True
    option_type = core.TyperOption.display_type_rich

    def _option_type(self: core.TyperOption, ctx: Any) -> str | None:
        if self.is_flag and self.metavar is None:
            return None
        return option_type(self, ctx)

    core.TyperOption.display_type_rich = _option_type  # type: ignore[method-assign]
    core.TyperArgument._usage_display_name = _argument_usage  # type: ignore[method-assign]
