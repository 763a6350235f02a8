"""The Dockerfiles copy every package the project installs (a missing one breaks commands in the image)."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _packages() -> list[str]:
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())
    return [p.rstrip("*") for p in data["tool"]["setuptools"]["packages"]["find"]["include"]]


@pytest.mark.parametrize("dockerfile", sorted((ROOT / "docker").glob("*.Dockerfile")), ids=lambda p: p.name)
def test_dockerfile_copies_every_package(dockerfile: Path) -> None:
    copied = set(re.findall(r"^COPY\s+(\S+)\s", dockerfile.read_text(), flags=re.M))
    missing = [p for p in _packages() if p not in copied]
    assert not missing, f"{dockerfile.name} does not COPY {missing}"
