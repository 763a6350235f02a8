"""The web dashboard in a real headless Chromium against a real `nr2 serve`: submit the demo scene
through the form, follow it to 100 % live, look at its job page (maps, metrics, downloads) and its
3D viewer (pixels read back from the WebGL canvas), cancel a second job, and see API errors as text.

The tests run in order on one server and one browser (module fixtures); each waits for what a person
would see, with generous limits (the jobs run on the CPU of a shared machine).
"""

from __future__ import annotations

import json
import time
import urllib.request
from pathlib import Path

import pytest
from browser_settings import NUM_DEPTH, VIEWS, WAIT

pytestmark = pytest.mark.browser



def wait_for(predicate, what: str, timeout: float = WAIT, every: float = 0.25):
    """Poll ``predicate`` until it returns something truthy; fail naming ``what``."""
    deadline = time.monotonic() + timeout
    last_error = None
    while time.monotonic() < deadline:
        try:
            value = predicate()
            if value:
                return value
        except Exception as exc:  # an element not there yet, a stale one after a re-render
            last_error = exc
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what} (last error: {last_error!r})")


def css(driver, selector: str):
    from selenium.webdriver.common.by import By

    return driver.find_elements(By.CSS_SELECTOR, selector)


def api_json(server: str, path: str) -> dict:
    with urllib.request.urlopen(server + path, timeout=10) as response:
        return json.load(response)


def click(driver, selector: str, what: str) -> None:
    """Click the element ``selector`` names, finding it again if the page re-rendered it in between
    (a StaleElementReference is retried; a click that happened is never repeated)."""

    def once() -> bool:
        css(driver, selector)[0].click()
        return True

    wait_for(once, what)


def confirm(driver) -> None:
    wait_for(lambda: driver.execute_script("return document.getElementById('confirm').open"), "the confirmation")
    click(driver, "#confirm-yes", "the confirmation's yes")


def submit_through_form(driver, server: str, archive: Path, params: dict[str, int], open_page: bool = True) -> str:
    """Open New job, pick the archive, fill the parameters, submit; returns the job id of the job page."""
    if open_page:
        driver.get(server + "/#/new")
    wait_for(lambda: css(driver, "#param-num_depth"), "the parameters form from GET /options")
    for name, value in params.items():
        field = css(driver, f"#param-{name}")[0]
        field.clear()
        field.send_keys(str(value))
    css(driver, "#pick-archive")[0].send_keys(str(archive))
    wait_for(lambda: "files" in css(driver, "#scene-summary")[0].text, "the scene summary")
    css(driver, "#submit")[0].click()
    url = wait_for(lambda: "#/jobs/" in driver.current_url and driver.current_url, "the job page after the upload")
    return url.split("#/jobs/")[1]


CANVAS_DATA = """
    const c = document.getElementById('cloud-canvas');
    const copy = document.createElement('canvas');
    copy.width = c.width; copy.height = c.height;
    const g = copy.getContext('2d');
    g.drawImage(c, 0, 0);
    const d = g.getImageData(0, 0, copy.width, copy.height).data;
"""
"""Script lines that read the WebGL canvas back into ``d`` (RGBA bytes) through a 2D copy."""


def canvas_pixels(driver) -> tuple[int, int]:
    """(pixels that differ from the viewer's background, all pixels), read back from the WebGL canvas."""
    return tuple(
        driver.execute_script(
            CANVAS_DATA
            + """
            let drawn = 0;
            for (let i = 0; i < d.length; i += 4) {
              if (Math.abs(d[i] - 0x11) + Math.abs(d[i + 1] - 0x15) + Math.abs(d[i + 2] - 0x1c) > 40) drawn++;
            }
            return [drawn, copy.width * copy.height];
            """
        )
    )


def green_pixels(driver) -> int:
    return driver.execute_script(
        CANVAS_DATA
        + """
        let n = 0;
        for (let i = 0; i < d.length; i += 4) if (d[i + 1] > 150 && d[i] < 120 && d[i + 2] < 160) n++;
        return n;
        """
    )


@pytest.fixture(scope="module")
def first_job(browser, server, scene_zip) -> dict:
    """The demo scene submitted through the form; the percents the job page showed while it ran."""
    job_id = submit_through_form(browser, server, scene_zip, {"num_depth": NUM_DEPTH})
    wait_for(lambda: css(browser, "section.job"), "the job page")
    browser.execute_script(
        """
        window.__percents = [];
        window.__heads = [];  // per progress shown: its status, and whether the Cancel button is the same node
        const s = document.querySelector('section.job');
        const button = () => s.querySelector(".job-actions [data-action='cancel']");
        window.__percents.push(s.dataset.percent);
        window.__lastButton = button();
        new MutationObserver(() => {
          window.__percents.push(s.dataset.percent);
          window.__heads.push([s.dataset.status, button() === window.__lastButton]);
          window.__lastButton = button();
        }).observe(s, {attributes: true, attributeFilter: ['data-percent']});
        """
    )
    wait_for(
        lambda: css(browser, "section.job")[0].get_attribute("data-status") in ("succeeded", "failed", "canceled"),
        "the job to end",
    )
    percents = [float(p) for p in browser.execute_script("return window.__percents") if p is not None]
    heads = [tuple(h) for h in browser.execute_script("return window.__heads")]
    status = css(browser, "section.job")[0].get_attribute("data-status")
    return {"id": job_id, "percents": percents, "heads": heads, "status": status}


def test_dashboard_lists_jobs_at_root(browser, server) -> None:
    browser.get(server + "/")
    wait_for(lambda: css(browser, "table.jobs"), "the job list")
    assert "nr2" in browser.title
    # The API is where it was: the dashboard did not take its routes.
    assert api_json(server, "/healthz")["status"] == "ok"
    assert "paths" in api_json(server, "/openapi.json")


def test_form_is_generated_from_options(browser, server) -> None:
    browser.get(server + "/#/new")
    wait_for(lambda: css(browser, "#param-num_depth"), "the parameters form")
    options = api_json(server, "/options")
    for name, value in options["defaults"].items():
        field = css(browser, f"#param-{name}")
        assert field, f"no form field for parameter {name}"
        if isinstance(value, bool):
            assert field[0].get_attribute("type") == "checkbox" and field[0].is_selected() == value
        elif isinstance(value, int):
            assert field[0].get_attribute("value") == str(value)
            prop = options["params_schema"]["properties"][name]
            assert field[0].get_attribute("min") == str(prop["minimum"])
            assert field[0].get_attribute("max") == str(prop["maximum"])
    assert options["params_schema"]["properties"]["num_depth"]["description"] in browser.page_source


def test_local_checks_refuse_a_bad_scene_before_upload(browser, server, scene, tmp_path) -> None:
    import zipfile

    broken = tmp_path / "broken.zip"
    with zipfile.ZipFile(broken, "w") as zf:
        for path in sorted(scene.rglob("*")):
            if path.is_file() and path.name != "pair.txt":
                zf.write(path, path.relative_to(scene).as_posix())
    before = api_json(server, "/jobs")["total"]
    browser.get(server + "/#/new")
    wait_for(lambda: css(browser, "#drop"), "the form")
    # Dropped on the drop zone: a file the page did not pick itself, in a drop event's DataTransfer.
    browser.execute_script(
        "const i = document.createElement('input'); i.type = 'file'; i.id = 'test-file'; document.body.append(i);"
    )
    css(browser, "#test-file")[0].send_keys(str(broken))
    browser.execute_script(
        """
        const dt = new DataTransfer();
        dt.items.add(document.getElementById('test-file').files[0]);
        document.getElementById('drop').dispatchEvent(new DragEvent('drop', {dataTransfer: dt, bubbles: true}));
        """
    )
    wait_for(lambda: "broken.zip" in css(browser, "#scene-summary")[0].text, "the dropped scene's summary")
    css(browser, "#submit")[0].click()
    text = wait_for(lambda: css(browser, "#scene-checks.bad")[0].text, "the local check's message")
    assert "pair.txt" in text and "missing" in text
    assert api_json(server, "/jobs")["total"] == before, "a scene refused here must not reach the server"


def test_a_picked_folder_is_listed_as_a_scene(browser, server, scene) -> None:
    browser.get(server + "/#/new")
    wait_for(lambda: css(browser, "#pick-folder"), "the form")
    css(browser, "#pick-folder")[0].send_keys(str(scene))
    text = wait_for(lambda: css(browser, "#scene-summary")[0].text, "the folder's summary")
    expected = sum(1 for p in scene.rglob("*") if p.is_file())
    assert f"{scene.name}: {expected} files, {VIEWS} views" in text, text
    assert not css(browser, "#submit")[0].get_attribute("disabled")


def test_demo_job_reaches_100_percent_live(first_job, server) -> None:
    assert first_job["status"] == "succeeded", api_json(server, f"/jobs/{first_job['id']}")
    percents = first_job["percents"]
    assert percents[-1] == 100.0
    assert any(0.0 < p < 100.0 for p in percents), f"no progress shown between 0 and 100 %: {percents}"
    assert percents == sorted(percents), f"the percent shown went down: {percents}"


def test_job_header_is_not_rebuilt_by_progress(first_job) -> None:
    """A progress update of the same status keeps the header's buttons (a rebuilt Cancel button loses
    a click that lands during the update, and made the cancel test flaky)."""
    heads = first_job["heads"]
    pairs = [(a, b) for a, b in zip(heads, heads[1:], strict=False) if a[0] == b[0]]
    assert pairs, f"no two progress updates of one status were seen: {heads}"
    rebuilt = [b for a, b in pairs if not b[1]]
    assert not rebuilt, f"the header was rebuilt by progress updates of one status: {heads}"


def test_job_page_shows_maps_metrics_log_and_downloads(browser, server, first_job, screenshot_dir) -> None:
    wait_for(lambda: len(css(browser, ".view-card[data-loaded='true']")) == VIEWS, f"{VIEWS} loaded view cards")
    for kind in ("depth", "confidence", "error"):
        maps = css(browser, f"canvas.map[data-kind='{kind}']")
        assert len(maps) == VIEWS, f"{len(maps)} {kind} maps"
        assert all(int(m.get_attribute("data-valid")) > 100 for m in maps), f"{kind} maps without values"
    images = css(browser, "img.input")
    widths = [browser.execute_script("return arguments[0].naturalWidth", i) for i in images]
    assert widths == [160] * VIEWS, widths
    assert "depth (m)" in browser.page_source
    wait_for(lambda: css(browser, "table.metrics-views tbody tr"), "the metrics table")
    assert len(css(browser, "table.metrics-views tbody tr")) == VIEWS
    assert css(browser, "table.kv.points"), "the scene has a ground-truth cloud: point metrics expected"
    names = {a.get_attribute("data-artifact") for a in css(browser, "#downloads a")}
    stored = {a["name"] for a in api_json(server, f"/jobs/{first_job['id']}/artifacts")["items"]}
    assert names == stored and "points.ply" in names
    log = css(browser, "#log")[0].text
    assert log.strip(), "the job's log is empty on its page"
    assert not css(browser, "#problems .problem"), css(browser, "#problems")[0].text
    browser.execute_script("window.scrollTo(0, 0)")
    browser.save_screenshot(str(screenshot_dir / "dashboard_job.png"))


def test_viewer_draws_the_cloud(browser, first_job, screenshot_dir) -> None:
    wait_for(lambda: css(browser, "#cloud-canvas[data-ready='true']"), "the 3D viewer", timeout=120)
    canvas = css(browser, "#cloud-canvas")[0]
    points = int(canvas.get_attribute("data-points"))
    assert points > 20, f"the viewer holds {points} points"
    assert int(canvas.get_attribute("data-cameras")) == VIEWS
    with_frusta, _ = canvas_pixels(browser)
    browser.execute_script("document.getElementById('frusta-toggle').click()")  # points only
    drawn, total = canvas_pixels(browser)
    assert drawn > min(points, 200), f"the viewer drew {drawn} of {total} pixels for {points} points"
    assert with_frusta > drawn, "the camera frusta drew nothing"
    # A bigger point size covers more pixels: the slider reaches the renderer.
    browser.execute_script(
        "const s = document.getElementById('point-size'); s.value = 6; s.dispatchEvent(new Event('input'));"
    )
    bigger, _ = canvas_pixels(browser)
    assert bigger > drawn * 1.5, (drawn, bigger)
    # The ground-truth cloud (green) appears with its toggle.
    before = green_pixels(browser)
    browser.execute_script("document.getElementById('gt-toggle').click()")
    wait_for(lambda: "ground truth" in css(browser, "#viewer-status")[0].text, "the ground-truth cloud")
    assert green_pixels(browser) > before + 500
    # Toggled off, it is gone again.
    browser.execute_script("document.getElementById('gt-toggle').click()")
    assert green_pixels(browser) < before + 100
    assert "ground truth" not in css(browser, "#viewer-status")[0].text
    # The screenshot: the fused cloud, the cameras and the ground truth.
    browser.execute_script(
        "document.getElementById('frusta-toggle').click(); document.getElementById('gt-toggle').click();"
        "const s = document.getElementById('point-size'); s.value = 3; s.dispatchEvent(new Event('input'));"
    )
    box = css(browser, "#viewer")[0]
    browser.execute_script("arguments[0].scrollIntoView()", box)
    box.screenshot(str(screenshot_dir / "dashboard_viewer.png"))


def _start_upload_elsewhere(server: str, scene: Path, params: dict, sent: int) -> tuple[str, str, int, str]:
    """Create a job and upload its first ``sent`` files, as an interrupted dashboard upload leaves it;
    returns (job id, the browser's local-storage key of that upload, files in the scene, its state)."""
    import hashlib
    import uuid

    from service.uploads import SCENE_PATTERNS

    files = sorted(
        rel
        for rel in (p.relative_to(scene).as_posix() for p in scene.rglob("*") if p.is_file())
        if any(pattern.match(rel) for pattern, _ in SCENE_PATTERNS)
    )
    listed = []
    for path in files:
        data = (scene / path).read_bytes()
        listed.append([path, len(data), hashlib.sha256(data).hexdigest()])
    # The key the dashboard derives for this scene and these parameters (upload.js fingerprint()).
    text = json.dumps({"params": params, "files": listed}, separators=(",", ":"))
    state_key = "nr2.upload." + hashlib.sha256(text.encode()).hexdigest()
    idempotency_key = f"nr2-dashboard-{uuid.uuid4().hex}"
    request = urllib.request.Request(
        server + "/jobs",
        data=json.dumps({"params": params}).encode(),
        headers={"Content-Type": "application/json", "Idempotency-Key": idempotency_key},
        method="POST",
    )
    with urllib.request.urlopen(request, timeout=10) as response:
        job_id = json.load(response)["id"]
    for path, _, digest in listed[:sent]:
        put = urllib.request.Request(
            f"{server}/jobs/{job_id}/files/{path}",
            data=(scene / path).read_bytes(),
            headers={"Content-Type": "application/octet-stream", "X-Content-SHA256": digest},
            method="PUT",
        )
        urllib.request.urlopen(put, timeout=10).close()
    state = json.dumps({"idempotencyKey": idempotency_key, "jobId": job_id})
    return job_id, state_key, len(listed), state


def test_upload_resumes_and_cancel_a_second_job(browser, server, scene, scene_zip, first_job, screenshot_dir) -> None:
    params = {"num_depth": 32}
    job_id, state_key, total, state = _start_upload_elsewhere(server, scene, params, sent=4)
    browser.get(server + "/#/new")
    wait_for(lambda: css(browser, "#scene-checks"), "the form")
    browser.execute_script("localStorage.setItem(arguments[0], arguments[1])", state_key, state)
    browser.execute_script(
        """
        window.__notes = [];
        new MutationObserver(() => window.__notes.push(document.getElementById('scene-checks').textContent))
          .observe(document.getElementById('scene-checks'), {childList: true, characterData: true, subtree: true});
        """
    )
    resumed = submit_through_form(browser, server, scene_zip, params, open_page=False)
    assert resumed == job_id, "the dashboard made a new job instead of resuming the interrupted upload"
    notes = " ".join(browser.execute_script("return window.__notes") or [])
    assert f"resuming the upload of job {job_id}: 4 of {total} files already sent" in notes, notes
    assert api_json(server, f"/jobs/{job_id}")["input"]["files"] == total
    assert browser.execute_script("return localStorage.getItem(arguments[0])", state_key) is None
    wait_for(lambda: css(browser, ".job-actions [data-action='cancel']:not([disabled])"), "the cancel button")
    click(browser, ".job-actions [data-action='cancel']:not([disabled])", "the cancel button")
    confirm(browser)
    wait_for(lambda: css(browser, "section.job")[0].get_attribute("data-status") == "canceled", "the job canceled")
    assert api_json(server, f"/jobs/{job_id}")["status"] == "canceled"
    browser.get(server + "/#/")
    wait_for(lambda: len(css(browser, "table.jobs tr[data-job]")) >= 2, "both jobs in the list")
    row = css(browser, f"tr[data-job='{job_id}']")[0]
    assert row.get_attribute("data-status") == "canceled"
    done = css(browser, f"tr[data-job='{first_job['id']}']")[0]
    assert done.get_attribute("data-status") == "succeeded" and "100.0 %" in done.text
    assert not css(browser, "#problems .problem"), css(browser, "#problems")[0].text
    browser.save_screenshot(str(screenshot_dir / "dashboard_list.png"))
    # The status filter asks the server for one status.
    from selenium.webdriver.support.ui import Select

    Select(css(browser, "#status-filter")[0]).select_by_value("canceled")
    wait_for(lambda: not css(browser, f"tr[data-job='{first_job['id']}']"), "the filter to hide the succeeded job")
    assert css(browser, f"tr[data-job='{job_id}']")


def test_delete_asks_first(browser, server, first_job) -> None:
    browser.get(server + "/#/?status=canceled")
    row = wait_for(lambda: css(browser, "table.jobs tr[data-job]"), "the canceled job")[0]
    job_id = row.get_attribute("data-job")
    click(browser, f"tr[data-job='{job_id}'] [data-action='delete']", "the delete button")
    wait_for(lambda: browser.execute_script("return document.getElementById('confirm').open"), "the confirmation")
    click(browser, "#confirm-no", "the confirmation's keep")
    assert api_json(server, f"/jobs/{job_id}")["id"] == job_id, "Keep must not delete"
    click(browser, f"tr[data-job='{job_id}'] [data-action='delete']", "the delete button")
    confirm(browser)
    wait_for(lambda: not css(browser, f"tr[data-job='{job_id}']"), "the deleted job to leave the list")
    with pytest.raises(urllib.error.HTTPError) as info:
        api_json(server, f"/jobs/{job_id}")
    assert info.value.code == 404


def test_api_errors_are_shown_as_text(browser, server) -> None:
    browser.get(server + "/#/")
    wait_for(lambda: css(browser, "table.jobs"), "the list")
    key = css(browser, "#api-key")[0]
    key.send_keys("nr2_not_a_real_key")
    css(browser, "#api-key-save")[0].click()
    text = wait_for(lambda: css(browser, "#problems .problem-text")[0].text, "the API's problem shown")
    assert "HTTP 401" in text and "GET /jobs" in text
    # The server's own detail, not a generic message.
    with pytest.raises(urllib.error.HTTPError) as info:
        urllib.request.urlopen(
            urllib.request.Request(server + "/jobs", headers={"X-API-Key": "nr2_not_a_real_key"}), timeout=10
        )
    assert json.load(info.value)["detail"] in text
    assert browser.execute_script("return sessionStorage.getItem('nr2.apiKey')") == "nr2_not_a_real_key"
    key.clear()
    css(browser, "#api-key-save")[0].click()
    browser.get(server + "/#/jobs/nojob")
    text = wait_for(lambda: css(browser, "#problems .problem-text")[0].text, "the 404 problem")
    assert "HTTP 404" in text
