"""Photos without cameras in the dashboard: a picked folder of photos (no images/, no cams/, no
pair.txt) passes the page's own checks as a photo scene, is sent as images/NAME and accepted by the
server, whose job runs structure from motion first; a views parameter, or fewer than 3 photos, is
refused by the page before anything is sent.

Noise photos make structure from motion fail fast (no photo registers), which is enough to see the
sfm progress on the job page; one full job on the photos of a small synthetic scene (cameras not
sent, depth at max_dim 64) shows the finished SfM and each view's undistorted photo. Same server and
browser as test_dashboard.py (session fixtures of conftest.py).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from test_dashboard import api_json, css, wait_for

pytestmark = pytest.mark.browser

PHOTO_JOB_VIEWS = 6
"""Photos of the full photo job (structure from motion, then depth at max_dim 64)."""


def noise_photos(folder: Path, count: int) -> Path:
    """``count`` PNG photos of noise, 160x120, named like a camera's files, directly in ``folder``."""
    folder.mkdir(parents=True)
    rng = np.random.default_rng(5)
    for k in range(count):
        Image.fromarray(rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)).save(folder / f"IMG_{k:04d}.png")
    return folder


def open_new_job(browser, server: str) -> None:
    browser.get(server + "/#/")
    browser.get(server + "/#/new")
    wait_for(lambda: css(browser, "#param-num_depth"), "the parameters form from GET /options")


def pick_folder(browser, folder: Path) -> str:
    css(browser, "#pick-folder")[0].send_keys(str(folder))

    def summary() -> str | None:
        text = css(browser, "#scene-summary")[0].text
        return text if folder.name in text else None

    return wait_for(summary, "the folder's summary")


def refused(browser) -> None:
    """Fail with the page's message when the upload was refused (here or by the server)."""
    bad = css(browser, "#scene-checks.bad")
    if bad and bad[0].text:
        raise pytest.fail.Exception(f"the photo scene was refused: {bad[0].text}")


def local_refusal(browser, server: str, folder: Path, views: str = "") -> str:
    """Pick ``folder``, set the views field, submit; the page's own check message (nothing may reach the server)."""
    before = api_json(server, "/jobs")["total"]
    open_new_job(browser, server)
    if views:
        css(browser, "#param-views")[0].send_keys(views)
    pick_folder(browser, folder)
    css(browser, "#submit")[0].click()
    text = wait_for(lambda: css(browser, "#scene-checks.bad")[0].text, "the local check's message")
    assert api_json(server, "/jobs")["total"] == before, "a scene refused here must not reach the server"
    return text


def test_a_folder_of_photos_is_accepted_as_a_photo_scene(browser, server, tmp_path) -> None:
    folder = noise_photos(tmp_path / "holiday", 4)
    open_new_job(browser, server)
    assert "photos without cameras" in css(browser, "#drop")[0].text
    summary = pick_folder(browser, folder)
    assert "holiday: 4 files, 4 photos without cameras (the job runs structure from motion first)" in summary, summary
    assert css(browser, "#scene-summary")[0].get_attribute("data-kind") == "photos"
    assert not css(browser, "#submit")[0].get_attribute("disabled")
    browser.execute_script(
        """
        window.__notes = [];
        new MutationObserver(() => window.__notes.push(document.getElementById('scene-checks').textContent))
          .observe(document.getElementById('scene-checks'), {childList: true, characterData: true, subtree: true});
        """
    )
    css(browser, "#submit")[0].click()
    url = wait_for(lambda: "#/jobs/" in browser.current_url and browser.current_url or refused(browser), "the job page")
    job_id = url.split("#/jobs/")[1]
    notes = " ".join(browser.execute_script("return window.__notes") or [])
    assert "checked here: 4 photos without cameras; the job runs structure from motion first" in notes, notes
    # The server took what the page accepted: the photos as images/NAME, nothing else.
    sent = sorted(f["path"] for f in api_json(server, f"/jobs/{job_id}/files"))
    assert sent == [f"images/IMG_{k:04d}.png" for k in range(4)]
    ended = "section.job[data-status='succeeded'], section.job[data-status='failed']"
    wait_for(lambda: css(browser, ended), "the job to end")
    job = api_json(server, f"/jobs/{job_id}")
    assert job["status"] == "failed" and job["sfm"] is not None, job
    fact = wait_for(lambda: css(browser, "dd[data-fact='structure from motion']")[0].text, "the sfm progress shown")
    sfm = job["sfm"]
    assert f"{sfm['registered']} / 4 photos registered" in fact and f"features {sfm['features_done']} / 4" in fact, fact
    error = wait_for(lambda: css(browser, "dd.error")[0].text, "the error on the job page")
    assert "structure from motion registered fewer than 3 of 4 photos" in error, error


def test_a_photo_scene_with_views_or_too_few_photos_is_refused_here(browser, server, tmp_path) -> None:
    folder = noise_photos(tmp_path / "photos", 3)
    text = local_refusal(browser, server, folder, views="0, 1, 2")
    assert (
        "params.views cannot be used with photos without cameras: view ids are given after structure from motion"
        in text
    ), text
    assert "cams/" not in text, "a photo scene is not an MVSNet scene missing its cameras"
    text = local_refusal(browser, server, noise_photos(tmp_path / "two", 2))
    assert "images: found 2 JPEG/PNG photo(s); structure from motion needs at least 3" in text


def test_a_photo_name_beside_cameras_is_refused_here(browser, server, scene, tmp_path) -> None:
    import shutil

    mixed = tmp_path / "mixed"
    shutil.copytree(scene, mixed)
    noise_photos(tmp_path / "extra", 1)
    shutil.copy(tmp_path / "extra" / "IMG_0000.png", mixed / "images" / "IMG_0000.png")
    text = local_refusal(browser, server, mixed)
    assert "images/IMG_0000.png: a scene with cameras (cams/, pair.txt) names its images by view id" in text, text


def test_a_photo_job_runs_sfm_then_shows_its_views(browser, server, tmp_path) -> None:
    """Photos of a synthetic scene (its cameras not sent) through the form, to the end: the job page
    shows the finished structure from motion and each view's undistorted photo beside its depth map."""
    from mvs.synth import generate_scene

    truth = generate_scene(tmp_path / "truth", 3, kind="object", views=PHOTO_JOB_VIEWS, size=(480, 384))
    folder = tmp_path / "garden" / "images"
    folder.mkdir(parents=True)
    for k, path in enumerate(sorted((truth / "images").iterdir())):
        with Image.open(path) as image:
            image.convert("RGB").save(folder / f"IMG_{k:04d}.JPG", quality=92)
    open_new_job(browser, server)
    for name, value in {"num_depth": 16, "max_dim": 64, "sfm_max_dim": 640}.items():
        field = css(browser, f"#param-{name}")[0]
        field.clear()
        field.send_keys(str(value))
    assert "photos without cameras" in pick_folder(browser, folder.parent)
    css(browser, "#submit")[0].click()
    wait_for(lambda: "#/jobs/" in browser.current_url or refused(browser), "the job page")
    ended = "section.job[data-status='succeeded'], section.job[data-status='failed']"
    status = wait_for(lambda: css(browser, ended), "the job to end")[0].get_attribute("data-status")
    job_id = browser.current_url.split("#/jobs/")[1]
    assert status == "succeeded", api_json(server, f"/jobs/{job_id}")
    fact = css(browser, "dd[data-fact='structure from motion']")[0].text
    assert fact.startswith("done") and f"{PHOTO_JOB_VIEWS} / {PHOTO_JOB_VIEWS} photos registered" in fact, fact
    cards = wait_for(lambda: len(css(browser, ".view-card[data-loaded='true']")) == PHOTO_JOB_VIEWS, "the view cards")
    assert cards
    captions = [c.text for c in css(browser, "figure[data-kind='image'] figcaption")]
    assert len(captions) == PHOTO_JOB_VIEWS and all(c.startswith("sfm/images/") for c in captions), captions
    widths = [browser.execute_script("return arguments[0].naturalWidth", i) for i in css(browser, "img.input")]
    assert all(w > 0 for w in widths), widths
