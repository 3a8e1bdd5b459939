"""The console against a gallery of 210 persons under a rate limit (issue 20, item 9).

Opening Persons used to send 223 requests at once (the whole list, one face list per person, every
thumbnail) and typing four letters 424 more; with a rate limit the console then met 429. Now it pages
on the server, debounces the search, loads a card's samples only once it is in view, and keeps at most
four of those requests in flight.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from service.app import create_app
from service.auth import generate_key, hash_key_line
from service.config import Settings
from service.core import build_core
from service.enrollment import enroll_face
from service.vision.pipeline import VisionPipeline
from tests.browser.conftest import LiveServer, Page
from tests.conftest import fixture_image
from tests.live import serving

pytestmark = pytest.mark.browser

PERSONS = 210
PHOTOS = ("person01146+0+0.jpg", "person02146+0+0.jpg", "person03146+0+0.jpg")


@pytest.fixture(scope="module")
def live(
    tmp_path_factory: pytest.TempPathFactory, pipeline: VisionPipeline, model_cache: Path
) -> Iterator[LiveServer]:
    """A server of its own (the other browser tests count persons), 210 persons, the first three with a
    photo, and a rate limit the old console passed at once."""
    keys = {"operator": generate_key(), "robot": generate_key()}
    settings = Settings(
        data_dir=tmp_path_factory.mktemp("scale"),
        model_cache_dir=model_cache,
        threads=1,
        api_keys=[hash_key_line(key_id=f"{role}-1", role=role, key=key) for role, key in keys.items()],
        rate_limit_per_s=10.0,
        rate_limit_burst=60,
    )
    core = build_core(settings, pipeline=pipeline)
    try:
        for i in range(PERSONS):
            person = core.gallery.create_person(name=f"Person {i:03d}", metadata={})
            if i < len(PHOTOS):
                enroll_face(core, person_id=person.id, data=fixture_image(PHOTOS[i]).read_bytes())
        with serving(create_app(settings, core=core)) as port:
            yield LiveServer(
                url=f"http://127.0.0.1:{port}", operator_key=keys["operator"], robot_key=keys["robot"]
            )
    finally:
        core.close()


@dataclass
class Traffic:
    """The API requests a page sent, the most in flight at once, and the statuses it got."""

    sent: list[str] = field(default_factory=list)
    statuses: list[int] = field(default_factory=list)
    in_flight: int = 0
    most: int = 0
    last: float = 0.0

    def watch(self, page: Any) -> None:
        def started(request: Any) -> None:
            if "/v1/" in request.url:
                self.sent.append(request.url)
                self.in_flight += 1
                self.most = max(self.most, self.in_flight)
                self.last = time.monotonic()

        def ended(request: Any) -> None:
            if "/v1/" in request.url:
                self.in_flight -= 1
                self.last = time.monotonic()
                response = request.response()
                self.statuses.append(response.status if response else 0)

        page.on("request", started)
        page.on("requestfinished", ended)
        page.on("requestfailed", ended)

    def settle(self, page: Any, quiet_s: float = 0.8) -> None:
        """Wait until no API request has started or ended for ``quiet_s`` (past the search's 300 ms
        debounce); Playwright's "networkidle" is a load state, reached once per page load."""
        deadline = time.monotonic() + 30
        while self.in_flight or time.monotonic() - self.last < quiet_s:
            assert time.monotonic() < deadline, "the console never went quiet"
            page.wait_for_timeout(100)


def test_persons_page_costs_a_page_of_requests_not_one_per_person(page: Page, live: LiveServer) -> None:
    p = page.page
    p.goto(f"{live.url}/console/#evaluation")
    p.fill("#api-key", live.operator_key)
    p.click("#key-form button")
    traffic = Traffic()
    traffic.watch(p)

    p.click("nav a[data-page=persons]")
    p.wait_for_selector("#person-count:has-text('210 of 210')")
    p.wait_for_function("() => document.querySelectorAll('li.person img.thumb').length === 3")
    traffic.settle(p)
    assert len(p.locator("li.person").all()) == 24
    assert p.inner_text("#person-range") == "1–24 of 210"
    opened = len(traffic.sent)
    assert opened <= 30, traffic.sent  # the page, the face lists of the cards in view, 3 thumbnails
    assert sum("/faces?" in u or u.endswith("/faces") for u in traffic.sent) < 24  # lazily: in view only

    before = len(traffic.sent)
    p.locator("#person-search").press_sequentially("n 20", delay=40)
    p.wait_for_selector("#person-count:has-text('10 of 210')")
    traffic.settle(p)
    searches = [u for u in traffic.sent[before:] if "/v1/persons?" in u]
    assert len(searches) <= 2, searches  # debounced: one search and one count, not one per letter
    assert len(traffic.sent) - before <= 15, traffic.sent[before:]

    p.fill("#person-search", "")
    p.wait_for_selector("#person-count:has-text('210 of 210')")
    traffic.settle(p)
    p.click("#person-next")
    p.wait_for_selector("#person-range:has-text('25–48 of 210')")
    assert "Person 024" in p.locator("li.person").first.inner_text()

    assert traffic.most <= 5, traffic.most  # four limited requests, plus a page or count request
    assert 429 not in traffic.statuses and all(s < 400 for s in traffic.statuses), traffic.statuses
