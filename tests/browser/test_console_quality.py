"""The console shows each sample's enrolment quality, and a photo below the bar is enrolled only on request.

The server here has a strict pose bar (|yaw| ≤ 10°), so a fixture photo turned 15° misses it.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from service.app import create_app
from service.auth import generate_key, hash_key_line
from service.config import Settings
from service.core import build_core
from service.vision.pipeline import VisionPipeline
from tests.browser.conftest import LiveServer, Page
from tests.conftest import fixture_image
from tests.live import serving

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def live(
    tmp_path_factory: pytest.TempPathFactory, pipeline: VisionPipeline, model_cache: Path
) -> Iterator[LiveServer]:
    keys = {"operator": generate_key(), "robot": generate_key()}
    settings = Settings(
        data_dir=tmp_path_factory.mktemp("browser-quality"),
        model_cache_dir=model_cache,
        threads=1,
        api_keys=[hash_key_line(key_id=f"{role}-1", role=role, key=key) for role, key in keys.items()],
        enrollment_max_abs_yaw_deg=10.0,
    )
    core = build_core(settings, pipeline=pipeline)
    try:
        with serving(create_app(settings, core=core)) as port:
            yield LiveServer(
                url=f"http://127.0.0.1:{port}", operator_key=keys["operator"], robot_key=keys["robot"]
            )
    finally:
        core.close()


def test_weak_samples_are_refused_then_enrolled_on_request_and_marked(page: Page, live: LiveServer) -> None:
    p = page.page
    p.goto(f"{live.url}/console/#persons")
    p.fill("#api-key", live.operator_key)
    p.click("#key-form button")
    p.wait_for_selector("#key-state:has-text('key set')")
    p.fill("#new-person-name", "Ada Lovelace")
    p.click("#create-person button")
    card = p.locator("li.person", has_text="Ada Lovelace")
    card.wait_for()

    # A frontal photo clears the bar: its caption shows its measures, and it is not marked weak.
    card.locator("input.enrol-file").set_input_files(str(fixture_image("person01146+0+0.jpg")))
    p.wait_for_selector("#message.ok:has-text('Enrolled a photo of Ada Lovelace')")
    good = card.locator("figure.face").first
    good.locator("figcaption.quality:has-text('eyes')").wait_for()
    assert "weak" not in (good.get_attribute("class") or "")
    assert "sharpness" in (good.locator("img.thumb").get_attribute("title") or "")

    # A turned photo misses it: the console says why and asks; declined, nothing is stored.
    dialogs: list[str] = []

    def decline(dialog: Any) -> None:
        dialogs.append(dialog.message)
        dialog.dismiss()

    p.once("dialog", decline)
    card.locator("input.enrol-file").set_input_files(str(fixture_image("person01145+0-15.jpg")))
    p.wait_for_selector("#message.error:has-text('Not enrolled')")
    assert "yaw" in dialogs[0] and "beyond ±10" in dialogs[0]
    assert "yaw" in p.inner_text("#message")
    person_id = card.get_attribute("data-person-id")
    faces_url = f"{live.url}/v1/persons/{person_id}/faces"
    operator = {"X-API-Key": live.operator_key}
    assert httpx.get(faces_url, headers=operator).json()["total"] == 1

    # Accepted, it is enrolled with force and marked weak, with what it missed.
    p.once("dialog", lambda dialog: dialog.accept())
    card.locator("input.enrol-file").set_input_files(str(fixture_image("person01145+0-15.jpg")))
    p.wait_for_selector("#message.ok:has-text('Enrolled a weak photo of Ada Lovelace')")
    # The list is re-rendered after an enrolment and a card's samples load once it is in view: wait for both.
    p.wait_for_function("() => document.querySelectorAll('li.person figure.face figcaption').length === 2")
    weak = card.locator("figure.face.weak")
    assert weak.count() == 1 and "weak: yaw" in weak.locator("figcaption.quality").inner_text()
    assert "below the bar" in (weak.locator("img.thumb").get_attribute("title") or "")

    faces = httpx.get(faces_url, headers=operator).json()["items"]
    assert sorted(f["quality"]["flagged"] for f in faces) == [False, True]
    assert weak.get_attribute("data-face-id") == next(f["id"] for f in faces if f["quality"]["flagged"])
    assert page.outside == []
