"""The console and the docs in a real (headless) Chromium: what an operator does, with no internet."""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest

from tests.browser.conftest import LiveServer, Page, screenshot
from tests.conftest import fixture_image

pytestmark = pytest.mark.browser


@pytest.mark.parametrize(
    "path, ready",
    [
        ("/docs", ".swagger-ui .info .title"),
        ("/redoc", "h1"),
        ("/console/", "nav a.active"),
    ],
)
def test_pages_load_completely_with_nothing_from_another_host(
    page: Page, live: LiveServer, path: str, ready: str, tmp_path: Path
) -> None:
    failed: list[str] = []
    page.page.on("requestfailed", lambda r: failed.append(f"{r.url} {r.failure}"))
    page.page.goto(live.url + path)
    page.page.wait_for_load_state("networkidle")
    assert "ActiveFace" in page.page.locator(ready).first.inner_text() or path == "/console/"
    assert page.outside == [], "requests that would have left the machine"
    # Same-origin assets all loaded; only ReDoc's hard-coded CDN logo is refused, by the page's CSP.
    assert all(" csp" in f or "cdn.redoc.ly" in f for f in failed), failed
    if path == "/docs":
        assert page.page.locator("button.authorize").count() == 1  # securitySchemes → Authorize
        screenshot(page.page, "docs", tmp_path)


def _use_key(page: Page, key: str) -> None:
    page.page.fill("#api-key", key)
    page.page.click("#key-form button")
    page.page.wait_for_selector("#key-state:has-text('key set')")


def test_operator_workflow(page: Page, live: LiveServer, tmp_path: Path) -> None:
    p = page.page
    p.goto(f"{live.url}/console/#persons")
    p.wait_for_selector("#message.error:has-text('401')")  # no key yet: the API says so, the page shows it
    _use_key(page, live.operator_key)

    # Create two persons, enrol a photo of each by upload.
    for name, photo in (("Ada Lovelace", "person01146+0+0.jpg"), ("Grace Hopper", "person02146+0+0.jpg")):
        p.fill("#new-person-name", name)
        p.click("#create-person button")
        card = p.locator("li.person", has_text=name)
        card.wait_for()
        card.locator("input.enrol-file").set_input_files(str(fixture_image(photo)))
        p.wait_for_selector(f"#message.ok:has-text('Enrolled a photo of {name}')")
    ada = p.locator("li.person", has_text="Ada Lovelace")
    thumb = ada.locator("img.thumb").first
    thumb.wait_for()
    p.wait_for_function("img => img.complete && img.naturalWidth > 0", arg=thumb.element_handle())
    assert "1 sample" in ada.inner_text()
    # The same photo again is refused as a duplicate, not stored twice.
    ada.locator("input.enrol-file").set_input_files(str(fixture_image("person01146+0+0.jpg")))
    p.wait_for_selector("#message.error:has-text('already has this photo')")
    ada.locator("input.enrol-file").set_input_files(str(fixture_image("person01145+0-15.jpg")))
    p.wait_for_selector("#message.ok:has-text('Enrolled a photo of Ada Lovelace')")
    p.wait_for_function("() => document.querySelectorAll('li.person img.thumb').length === 3")
    p.fill("#person-search", "")
    screenshot(p, "persons", tmp_path)

    # Search filters the list.
    p.fill("#person-search", "grace")
    p.wait_for_selector("#person-count:has-text('1 of 2')")
    p.fill("#person-search", "")
    p.wait_for_selector("#person-count:has-text('2 of 2')")

    # Rename.
    grace = p.locator("li.person", has_text="Grace Hopper")
    grace.locator("input[aria-label=name]").fill("Rear Admiral Hopper")
    grace.locator("button:has-text('Rename')").click()
    p.wait_for_selector("li.person .person-name:has-text('Rear Admiral Hopper')")

    # Recognize another photo of Ada: her name is drawn and listed.
    p.click("nav a[data-page=recognize]")
    p.set_input_files("#recognize-file", str(fixture_image("person01244+0-30.jpg")))
    p.wait_for_selector("#recognize-table td.identity:has-text('Ada Lovelace')")
    assert "1 face(s)" in p.inner_text("#recognize-summary")
    screenshot(p, "recognize", tmp_path)

    # Delete Ada (confirming the dialog); she is gone from the list and from recognition.
    p.click("nav a[data-page=persons]")
    p.once("dialog", lambda dialog: dialog.accept())
    p.locator("li.person", has_text="Ada Lovelace").locator("button.danger").click()
    p.wait_for_selector("#message.ok:has-text('Deleted Ada Lovelace')")
    p.wait_for_selector("#person-count:has-text('1 of 1')")
    answer = httpx.post(
        f"{live.url}/v1/recognize",
        files={"image": ("q.jpg", fixture_image("person01244+0-30.jpg").read_bytes(), "image/jpeg")},
        headers={"X-API-Key": live.robot_key},
    ).json()
    assert answer["faces"][0]["identity"] is None or answer["faces"][0]["identity"]["name"] != "Ada Lovelace"
    assert page.outside == []


def test_robot_key_cannot_read_gallery_photos_in_the_console(page: Page, live: LiveServer) -> None:
    p = page.page
    p.goto(f"{live.url}/console/#persons")
    _use_key(page, live.robot_key)
    p.wait_for_selector("#message.error:has-text('403 forbidden')")


def test_sessions_page_shows_decisions_and_synthesized_views(
    page: Page, live: LiveServer, tmp_path: Path
) -> None:
    p = page.page
    operator = {"X-API-Key": live.operator_key}
    person = httpx.post(f"{live.url}/v1/persons", json={"name": "person03"}, headers=operator).json()
    frontal = fixture_image("person03146+0+0.jpg").read_bytes()
    httpx.post(
        f"{live.url}/v1/persons/{person['id']}/faces",
        files={"image": ("f.jpg", frontal, "image/jpeg")},
        headers=operator,
    )
    p.goto(f"{live.url}/console/#sessions")
    _use_key(page, live.operator_key)  # an operator may drive a session too, and may list them all
    p.set_input_files("#session-file", str(fixture_image("person03143+0-45.jpg")))
    p.click("#session-form button[type=submit]")
    p.wait_for_selector("#session-table tbody tr td.action")
    p.wait_for_function("() => document.querySelectorAll('#session-table td.views img').length >= 2")
    session_id = p.inner_text("#session-id").split(" ")[0]
    assert len(session_id) >= 16
    if "(done)" not in p.inner_text("#session-id"):
        p.set_input_files("#session-file", str(fixture_image("person03144+0-30.jpg")))
        p.click("#session-form button[type=submit]")
        p.wait_for_function("() => document.querySelectorAll('#session-table tbody tr').length === 2")
    # The live list (refreshed every 2 s) shows it; "Watch" follows it.
    row = p.locator("#live-table tbody tr", has_text=session_id)
    row.wait_for()
    row.locator("button:has-text('Watch')").click()
    p.wait_for_selector("#watch-state:has-text('last_decision')")
    assert p.input_value("#watch-id") == session_id
    screenshot(p, "sessions", tmp_path)
    p.click("#watch-stop")
    assert page.outside == []


def test_evaluation_page_shows_the_plots(page: Page, live: LiveServer, tmp_path: Path) -> None:
    p = page.page
    p.goto(f"{live.url}/console/#evaluation")
    p.wait_for_selector(".plot img")
    p.wait_for_function("() => [...document.querySelectorAll('.plot img')].every(i => i.naturalWidth > 0)")
    screenshot(p, "evaluation", tmp_path)


def test_camera_enrolment_sends_the_captured_frame(page: Page, live: LiveServer) -> None:
    # Chromium's fake camera shows a test pattern, not a face: the captured frame reaches the API, which
    # answers no_face, and the console says so. (A real webcam in front of a person enrols them.)
    p = page.page
    operator = {"X-API-Key": live.operator_key}
    httpx.post(f"{live.url}/v1/persons", json={"name": "Camera Subject"}, headers=operator)
    p.goto(f"{live.url}/console/#persons")
    _use_key(page, live.operator_key)
    card = p.locator("li.person", has_text="Camera Subject")
    card.locator("button:has-text('Camera')").click()
    p.wait_for_selector("#camera-panel:not([hidden])")
    p.wait_for_function("() => document.querySelector('#camera-video').videoWidth > 0")
    p.click("#camera-capture")
    p.wait_for_selector("#message.error:has-text('no_face')")
    p.click("#camera-close")
    assert p.locator("#camera-panel").is_hidden()
