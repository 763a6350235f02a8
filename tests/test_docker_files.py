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


def _admitted(dockerfile: Path) -> list[str]:
    ignore = (dockerfile.parent / f"{dockerfile.name}.dockerignore").read_text().splitlines()
    return [line[1:].rstrip("/") for line in ignore if line.startswith("!")]


@pytest.mark.parametrize("dockerfile", sorted((ROOT / "docker").glob("*.Dockerfile")), ids=lambda p: p.name)
def test_dockerignore_admits_every_copied_source(dockerfile: Path) -> None:
    """Each COPY source from the build context is let through its .dockerignore (else the build fails)."""
    sources = re.findall(r"^COPY\s+(?!--from)(.+)\s+\S+$", dockerfile.read_text(), flags=re.M)
    admitted = _admitted(dockerfile)
    for line in sources:
        for src in line.split():
            top = src.rstrip("*").split("/")[0]
            assert top in admitted, f"{dockerfile.name}: COPY {src} but {dockerfile.name}.dockerignore excludes {top}"


def test_api_image_builds_the_dashboard_it_serves() -> None:
    text = (ROOT / "docker" / "api.Dockerfile").read_text()
    assert re.search(r"^FROM node:\S+ AS dashboard$", text, flags=re.M)
    assert "RUN npm ci" in text and "npm run build" in text
    assert re.search(r"^COPY --from=dashboard \S+ \./service/dashboard$", text, flags=re.M)
