"""Fixtures of the browser tests: a real `nr2 serve` (SQLite, local objects, in-process jobs) on a free
port of this machine, a small synthetic scene with ground truth, and Debian's Chromium driven by
Selenium through chromedriver (headless, software WebGL).

Without Chromium, chromedriver, Selenium or the built dashboard the tests are skipped with the reason,
except under CI (``CI=true``), where a missing piece is a failure: .ci/run must prove the dashboard.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
import zipfile
from collections.abc import Iterator
from pathlib import Path

import pytest
from browser_settings import VIEWS

from service.api.dashboard import DASHBOARD_DIR, dashboard_built

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"


def _missing(what: str) -> None:
    message = f"browser tests need {what}; run `bash scripts/setup.sh`"
    if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
        pytest.fail(message)
    pytest.skip(message)


@pytest.fixture(scope="session")
def screenshot_dir() -> Path:
    """Where the tests save their screenshots: NR2_SCREENSHOT_DIR (docs/images to refresh the README's),
    default out/screenshots."""
    folder = Path(os.environ.get("NR2_SCREENSHOT_DIR", REPO / "out" / "screenshots"))
    folder.mkdir(parents=True, exist_ok=True)
    return folder


@pytest.fixture(scope="session")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A synthetic scene of VIEWS views, 160x128, with ground-truth depth maps and cloud."""
    root = tmp_path_factory.mktemp("scene") / "demo_scene"
    nr2 = Path(sys.executable).with_name("nr2")
    subprocess.run(
        [str(nr2), "synth", str(root), "--seed", "1", "--kind", "object", "--views", str(VIEWS), "--size", "160x128"],
        check=True,
        capture_output=True,
    )
    return root


@pytest.fixture(scope="session")
def scene_zip(scene: Path) -> Path:
    """The scene as a zip archive holding one top-level folder (as people zip a folder)."""
    archive = scene.parent / "demo_scene.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        for path in sorted(scene.rglob("*")):
            if path.is_file():
                zf.write(path, f"demo_scene/{path.relative_to(scene).as_posix()}")
    return archive


@pytest.fixture(scope="session")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The URL of a running `nr2 serve` with the embedded defaults in a temporary folder."""
    if not dashboard_built():
        _missing(f"the built dashboard ({DASHBOARD_DIR}/index.html)")
    data = tmp_path_factory.mktemp("service")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {k: v for k, v in os.environ.items() if not k.startswith("NR2_")}
    env |= {"NR2_DATA_DIR": str(data), "NR2_QUEUE": "inprocess", "NR2_LOG_JSON": "false", "NR2_SSE_POLL_SECONDS": "0.2"}
    nr2 = Path(sys.executable).with_name("nr2")
    log = open(data / "serve.log", "wb")
    proc = subprocess.Popen(
        [str(nr2), "serve", "--host", "127.0.0.1", "--port", str(port)], env=env, stdout=log, stderr=subprocess.STDOUT
    )
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while True:
        try:
            urllib.request.urlopen(url + "/readyz", timeout=2)
            break
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                proc.kill()
                pytest.fail(f"nr2 serve did not start: {(data / 'serve.log').read_text()[-2000:]}")
            time.sleep(0.3)
    yield url
    proc.terminate()
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
    log.close()


@pytest.fixture(scope="session")
def browser() -> Iterator[object]:
    """Headless Chromium under Selenium: no sandbox (root), SwiftShader for WebGL, a 1400x1000 window."""
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        _missing("selenium (pip install -e '.[dev]')")
    if not (os.path.exists(CHROMIUM) and os.path.exists(CHROMEDRIVER)):
        _missing("Debian's chromium and chromium-driver (apt-get install chromium chromium-driver)")
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in (
        "--headless=new",
        "--no-sandbox",
        "--disable-dev-shm-usage",
        "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader",
        "--window-size=1400,1000",
        "--force-device-scale-factor=1",
    ):
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=options)
    driver.set_script_timeout(60)
    yield driver
    driver.quit()
