"""The layers of docs/ARCHITECTURE.md, checked from the code's own imports (parsed, not run), and the
client and the API started in fresh interpreters where torch and open3d cannot be imported.

Rules (the picture in docs/ARCHITECTURE.md):

- ``mvs`` (the engine) imports nothing above it; of ``api_schemas`` only ``api_schemas.metrics``,
  the schema of the ``metrics.json`` it writes.
- ``api_schemas`` (the contract) imports no package above the engine.
- ``service`` never imports ``worker``: the one direction is ``worker -> service`` (the job store,
  the object storage, the settings, the logs, the queue), and never into ``service.api`` (HTTP).
- ``nr2_client`` imports the contract, and of the engine only its torch-free scene format
  (:data:`SCENE_FORMAT`); nothing it imports, however deep, imports torch or open3d.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
import textwrap
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("mvs", "api_schemas", "service", "worker", "nr2_client", "nr2_cli")
HEAVY = ("torch", "open3d")
"""What a laptop installing ``nr2[client]`` and the API image (``nr2[server]``) do not hold."""
SCENE_FORMAT = ("mvs", "mvs.errors", "mvs.check", "mvs.scene", "mvs.sfm", "mvs.sfm.photos", "mvs.io")
"""The engine's modules the client may import: reading and checking a scene folder (numpy and PIL)."""


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


@cache
def modules() -> dict[str, Path]:
    """Every module of the project's packages, by dotted name."""
    found = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            if "node_modules" not in path.parts:
                found[_module_name(path)] = path
    return found


@cache
def imports_of(name: str) -> frozenset[str]:
    """The absolute names a module imports anywhere in its file (also inside functions and
    ``TYPE_CHECKING`` blocks: a layer may not lean on another one lazily either)."""
    path = modules()[name]
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found.add(target)
            found.update(f"{target}.{alias.name}" for alias in node.names if f"{target}.{alias.name}" in modules())
    return frozenset(found)


def _top(name: str) -> str:
    return name.split(".", 1)[0]


def _within(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def closure(start: str) -> set[str]:
    """Every module ``start`` reaches through imports, with the packages each one's import runs."""
    seen: set[str] = set()
    todo = [start]
    while todo:
        name = todo.pop()
        parts = name.split(".")
        for k in range(1, len(parts) + 1):
            step = ".".join(parts[:k])
            if step in seen:
                continue
            seen.add(step)
            if step in modules():
                todo.extend(imports_of(step))
    return seen


def violations(source: str, forbidden: tuple[str, ...], allowed: tuple[str, ...] = ()) -> list[str]:
    return sorted(
        f"{name} imports {target}"
        for name in modules()
        if _within(name, (source,))
        for target in imports_of(name)
        if _within(target, forbidden) and not _within(target, allowed)
    )


def test_the_import_parser_sees_the_known_edges() -> None:
    assert "service.store.jobstore" in imports_of("worker.pipeline")
    assert "mvs.scene" in imports_of("nr2_client.local_scene")
    assert "service.store.transitions" in imports_of("service.store.jobstore")


def test_the_engine_imports_nothing_above_it() -> None:
    above = ("service", "worker", "nr2_client", "nr2_cli", "api_schemas")
    assert violations("mvs", above, allowed=("api_schemas.metrics",)) == []


def test_the_contract_imports_no_package_above_the_engine() -> None:
    assert violations("api_schemas", ("service", "worker", "nr2_client", "nr2_cli")) == []


def test_service_never_imports_the_worker() -> None:
    assert violations("service", ("worker", "nr2_client", "nr2_cli")) == []


def test_the_worker_uses_the_service_core_never_its_http_layer() -> None:
    assert violations("worker", ("service.api", "nr2_client", "nr2_cli")) == []


def test_the_client_imports_the_contract_and_the_scene_format_only() -> None:
    assert violations("nr2_client", ("mvs",), allowed=SCENE_FORMAT) == []
    assert violations("nr2_client", ("service", "worker", "nr2_cli")) == []


def heavy_reached(start: str) -> list[str]:
    """The imports of torch or open3d among the modules ``start`` reaches."""
    return sorted(
        f"{name} imports {target}"
        for name in closure(start)
        if name in modules()
        for target in imports_of(name)
        if _top(target) in HEAVY
    )


@pytest.mark.parametrize("start", ["nr2_client", "nr2_client.local_scene", "nr2_cli.app", "nr2_cli.commands.client"])
def test_nothing_the_client_imports_imports_torch_or_open3d(start: str) -> None:
    assert heavy_reached(start) == []


def test_nothing_the_api_imports_imports_torch_or_open3d() -> None:
    assert heavy_reached("service.api.app") == []


def _imported_at_import_time(name: str) -> set[str]:
    """The project modules ``name`` imports in its top-level statements (what importing it runs)."""
    tree = ast.parse(modules()[name].read_text())
    found: set[str] = set()
    for node in tree.body:
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            found.add(node.module)
            found.update(f"{node.module}.{alias.name}" for alias in node.names)
    return {m for m in found if m in modules()}


def test_no_module_imports_itself_back_at_import_time() -> None:
    graph = {name: _imported_at_import_time(name) for name in modules()}
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(name: str, path: list[str]) -> None:
        state[name] = 1
        for target in sorted(graph[name]):
            if state.get(target) == 1:
                cycles.append(path[path.index(target) :] + [target])
            elif target not in state:
                visit(target, path + [target])
        state[name] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])
    assert cycles == []


BLOCK_HEAVY = textwrap.dedent(
    """
    import importlib.abc
    import sys

    class _Refuse(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in {heavy!r}:
                raise ImportError(f"{{name}} is blocked: this test runs without torch and open3d")
            return None

    sys.meta_path.insert(0, _Refuse())
    try:
        import torch  # noqa: F401
    except ImportError:
        pass
    else:
        raise SystemExit("the import blocker let torch through")
    """
).format(heavy=set(HEAVY))


def run_without_heavy(code: str, tmp_path: Path) -> subprocess.CompletedProcess[str]:
    """``code`` in a fresh interpreter in which importing torch or open3d raises ImportError."""
    script = tmp_path / "blocked.py"
    script.write_text(BLOCK_HEAVY + textwrap.dedent(code))
    env = {k: v for k, v in os.environ.items() if not k.startswith("NR2_")}
    env["PYTHONPATH"] = str(ROOT)
    return subprocess.run(
        [sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120
    )


def test_the_client_works_without_torch_and_open3d(tmp_path: Path) -> None:
    from scene_factory import write_scene

    scene = tmp_path / "scene"
    write_scene(scene, num_views=3)
    done = run_without_heavy(
        f"""
        from typer.testing import CliRunner

        import nr2_client
        from nr2_cli.app import app, build_app
        from nr2_client.local_scene import open_scene

        with open_scene({str(scene)!r}) as local:
            print("views", local.views, "files", len(local.files))
        build_app("submit")  # the client's command family
        for command in ("submit", "status", "wait", "download", "cancel", "list"):
            result = CliRunner().invoke(app, [command, "--help"])
            assert result.exit_code == 0, (command, result.output)
        assert "torch" not in sys.modules and "open3d" not in sys.modules
        print("ok", nr2_client.__name__)
        """,
        tmp_path,
    )
    assert done.returncode == 0, done.stderr
    assert "views 3 files" in done.stdout and "ok nr2_client" in done.stdout


def test_the_api_serves_without_torch_and_open3d(tmp_path: Path) -> None:
    """The API image holds the server extra only: it starts, answers and takes jobs (NR2_QUEUE=celery)."""
    done = run_without_heavy(
        f"""
        from fastapi.testclient import TestClient

        from service.api.app import create_app
        from service.settings import Settings

        settings = Settings(data_dir={str(tmp_path / "data")!r}, queue="celery", broker_url="redis://127.0.0.1:1/0")
        with TestClient(create_app(settings, maintenance=False), client=("127.0.0.1", 5000)) as client:
            assert client.get("/healthz").status_code == 200
            created = client.post("/jobs", json={{}})
            assert created.status_code == 201, created.text
            assert client.get("/jobs/" + created.json()["id"]).json()["status"] == "uploading"
        assert "torch" not in sys.modules and "open3d" not in sys.modules
        print("ok")
        """,
        tmp_path,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().endswith("ok")


# --------------------------------------------------------------------------- packaging


def _extras() -> dict[str, list[str]]:
    import tomllib

    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]


def requirements(extra: str) -> set[str]:
    """The distribution names an extra pulls, its own ``nr2[...]`` references followed."""
    import re

    names: set[str] = set()
    for requirement in _extras()[extra]:
        name = re.match(r"[A-Za-z0-9_.-]+", requirement).group(0).lower()
        if name == "nr2":
            for inner in re.search(r"\[(.*)\]", requirement).group(1).split(","):
                names |= requirements(inner.strip())
        else:
            names.add(name)
    return names


def test_the_client_and_server_extras_pull_neither_torch_nor_open3d() -> None:
    assert requirements("client").isdisjoint(HEAVY)
    assert requirements("server").isdisjoint(HEAVY)
    assert set(HEAVY) <= requirements("worker")
    assert requirements("client") | requirements("server") | requirements("worker") <= requirements("dev")


def test_the_api_image_installs_the_server_extra_without_torch() -> None:
    text = (ROOT / "docker" / "api.Dockerfile").read_text()
    import re

    assert "pip install '.[server]'" in text and not re.search(r"pip install[^\n]*torch", text)
    for worker in ("worker.Dockerfile", "worker-cuda.Dockerfile"):
        assert "pip install '.[worker,sfm]'" in (ROOT / "docker" / worker).read_text()


def test_no_checkpoint_is_committed_twice() -> None:
    import hashlib

    if not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    listed = subprocess.run(["git", "ls-files", "*.pt"], cwd=ROOT, capture_output=True, text=True, check=True)
    by_digest: dict[str, list[str]] = {}
    for name in listed.stdout.split():
        if (ROOT / name).is_file():
            by_digest.setdefault(hashlib.sha256((ROOT / name).read_bytes()).hexdigest(), []).append(name)
    assert [names for names in by_digest.values() if len(names) > 1] == []
    assert "mvs/weights/nr2net.pt" in listed.stdout.split()


# --------------------------------------------------------------------------- handlers


ASYNC_CHECKED = ("service.api.routes", "service.jobs", "service.uploads", "service.api.downloads")


def _chain(node: ast.AST) -> str:
    """``a.b.c`` of an attribute chain (empty for anything else)."""
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if isinstance(node, ast.Name):
        parts.append(node.id)
        return ".".join(reversed(parts))
    return ""


def _blocking_calls(fn: ast.AsyncFunctionDef, coroutines: set[str]) -> list[str]:
    """Calls in ``fn``'s own body (not in lambdas or nested functions) that block: the job store, the
    object storage (but its async ``stream``), ``open``, or a function handed ``services`` first."""
    found = []
    awaited = {id(n.value) for n in ast.walk(fn) if isinstance(n, ast.Await)}
    todo = list(fn.body)
    while todo:
        node = todo.pop()
        if isinstance(node, ast.Lambda | ast.FunctionDef | ast.AsyncFunctionDef):
            continue
        todo.extend(ast.iter_child_nodes(node))
        if not isinstance(node, ast.Call) or id(node) in awaited:
            continue
        name = _chain(node.func)
        store = name.startswith(("services.store.", "services.storage.")) and not name.endswith(".stream")
        domain = bool(node.args) and isinstance(node.args[0], ast.Name) and node.args[0].id == "services"
        if store or name == "open" or (domain and name.rsplit(".", 1)[-1] not in coroutines):
            found.append(f"line {node.lineno}: {name}(...)")
    return found


def test_async_functions_of_the_api_never_block_the_event_loop() -> None:
    """An ``async def`` of the API sends the database, the storage and files through anyio (or is a
    plain ``def``, which FastAPI runs in its threadpool): see docs/ARCHITECTURE.md, "Handlers"."""
    checked = [name for name in modules() if _within(name, ASYNC_CHECKED)]
    trees = {name: ast.parse(modules()[name].read_text()) for name in checked}
    coroutines = {n.name for tree in trees.values() for n in ast.walk(tree) if isinstance(n, ast.AsyncFunctionDef)}
    blocking = [
        f"{name}.{fn.name} {call}"
        for name, tree in trees.items()
        for fn in ast.walk(tree)
        if isinstance(fn, ast.AsyncFunctionDef)
        for call in _blocking_calls(fn, coroutines)
    ]
    assert len(coroutines) >= 6, coroutines  # the parser sees the async functions
    assert blocking == []
