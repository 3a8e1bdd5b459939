""" "That's not X" in the console (issue 22): correct a recognize answer and a live session's answer, list
the corrections and undo one, in a real (headless) Chromium."""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest

from tests.browser.conftest import LiveServer, Page, screenshot
from tests.conftest import fixture_image

pytestmark = pytest.mark.browser

ENROLLED = "person01146+0+0.jpg"
QUERY = "person01147+0+15.jpg"


def _use_key(page: Page, key: str) -> None:
    page.page.fill("#api-key", key)
    page.page.click("#key-form button")
    page.page.wait_for_selector("#key-state:has-text('key set')")


def _recognize(page: Page, expected: str) -> None:
    page.page.set_input_files("#recognize-file", [])
    page.page.set_input_files("#recognize-file", str(fixture_image(QUERY)))
    page.page.wait_for_selector(f"#recognize-table td.identity:text-is('{expected}')")


def test_correct_list_and_undo(page: Page, live: LiveServer, tmp_path: Path) -> None:
    operator = {"X-API-Key": live.operator_key}
    person = httpx.post(f"{live.url}/v1/persons", json={"name": "Ada"}, headers=operator).json()
    enrolled = httpx.post(
        f"{live.url}/v1/persons/{person['id']}/faces",
        files={"image": ("a.jpg", fixture_image(ENROLLED).read_bytes(), "image/jpeg")},
        headers=operator,
    )
    assert enrolled.status_code == 201
    # A robot's session that named Ada (before any correction: it shows the same person).
    answer = httpx.post(
        f"{live.url}/v1/next-move",
        files={"image": ("s.jpg", fixture_image("person01145+0-15.jpg").read_bytes(), "image/jpeg")},
        headers={"X-API-Key": live.robot_key},
    ).json()
    assert answer["identity"]["name"] == "Ada"
    p = page.page
    p.goto(f"{live.url}/console/#recognize")
    _use_key(page, live.operator_key)

    # A recognize answer: "Not Ada", and the same face is no longer named Ada.
    _recognize(page, "Ada")
    p.click("#recognize-table button.not-this")
    p.wait_for_selector("#message.ok:has-text('is not Ada')")
    _recognize(page, "unknown")

    # The live session's answer, corrected from the sessions page.
    p.click("nav a[data-page=sessions]")
    row = p.locator("#live-table tr", has_text=answer["session_id"])
    row.locator("button.not-this").click()
    p.wait_for_selector("#message.ok:has-text('did not see Ada')")

    # Both are listed, with who made them; undoing them gives the name back (the session's frames show
    # the same person, so both must go).
    p.click("nav a[data-page=corrections]")
    p.wait_for_selector("#correction-count:has-text('2 shown of 2')")
    table = p.inner_text("#corrections-table")
    assert "image" in table and "session" in table and "operator-1" in table
    screenshot(p, "corrections", tmp_path)
    for origin, left in (("image", 1), ("session", 0)):
        p.locator("#corrections-table tr", has_text=origin).locator("button.undo").click()
        p.wait_for_selector(f"#correction-count:has-text('{left} shown of {left}')")
    p.click("nav a[data-page=recognize]")
    _recognize(page, "Ada")
    assert page.outside == []
