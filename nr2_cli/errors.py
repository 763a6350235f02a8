"""One table from exceptions to one-line messages and exit codes."""

from __future__ import annotations

from mvs.errors import CheckpointError, ConfigError, MVSError, SceneError, SfmError

# Exit codes: 0 success, 1 unexpected error, 2 usage (typer), then one per failure kind.
EXIT_SCENE = 3
EXIT_CONFIG = 4
EXIT_CHECKPOINT = 5
EXIT_ENGINE = 6

ERROR_TABLE: list[tuple[type[BaseException], int, str]] = [
    (SfmError, EXIT_SCENE, "structure from motion failed"),
    (SceneError, EXIT_SCENE, "bad scene"),
    (ConfigError, EXIT_CONFIG, "bad configuration"),
    (CheckpointError, EXIT_CHECKPOINT, "bad checkpoint"),
    (MVSError, EXIT_ENGINE, "engine error"),
]


def register_errors(table: list[tuple[type[BaseException], int, str]]) -> None:
    """Add entries (checked before the generic ones) for errors of other parts (client, service)."""
    ERROR_TABLE[:0] = table


def classify(exc: BaseException) -> tuple[int, str] | None:
    """The exit code and label for a known error, or None for an unexpected one."""
    for kind, code, label in ERROR_TABLE:
        if isinstance(exc, kind):
            return code, label
    return None
