"""A live server on loopback and headless Debian Chromium driven by Playwright.

Chromium comes from apt (``chromium``; ``.ci/run`` installs it), never from Playwright's own download,
which cannot work without internet. Without it these tests skip locally, and fail in CI (``CI=true``),
where they must run.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from service.app import create_app
from service.auth import generate_key, hash_key_line
from service.config import Settings
from service.core import build_core
from service.vision.pipeline import VisionPipeline
from tests.conftest import REPO
from tests.live import serving

CHROMIUM = os.environ.get("ACTIVEFACE_CHROMIUM", "/usr/bin/chromium")
IN_CI = os.environ.get("CI", "").lower() == "true"
#: ACTIVEFACE_WRITE_SCREENSHOTS=1 writes the console screenshots into docs/console/ (README figures).
SCREENSHOTS = REPO / "docs" / "console" if os.environ.get("ACTIVEFACE_WRITE_SCREENSHOTS") == "1" else None


def _browser_or_skip() -> Any:
    reason = None
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        reason = "playwright is not installed (make install installs it)"
    if reason is None and not (Path(CHROMIUM).is_file() or shutil.which(CHROMIUM)):
        reason = f"no Chromium at {CHROMIUM} (apt-get install chromium; set ACTIVEFACE_CHROMIUM)"
    if reason is not None:
        if IN_CI:
            pytest.fail(f"browser tests must run in CI: {reason}")
        pytest.skip(reason)
    return sync_playwright


@dataclass(frozen=True)
class LiveServer:
    url: str
    operator_key: str
    robot_key: str


@pytest.fixture(scope="module")
def live(
    tmp_path_factory: pytest.TempPathFactory, pipeline: VisionPipeline, model_cache: Path
) -> Iterator[LiveServer]:
    keys = {"operator": generate_key(), "robot": generate_key()}
    # An `activeface eval` output folder: the evaluation plot the README shows (out/eval is not in git).
    eval_dir = tmp_path_factory.mktemp("eval")
    shutil.copy(REPO / "docs" / "accuracy_vs_n_c.png", eval_dir / "accuracy_vs_n_c.png")
    settings = Settings(
        data_dir=tmp_path_factory.mktemp("browser"),
        model_cache_dir=model_cache,
        threads=1,
        api_keys=[hash_key_line(key_id=f"{role}-1", role=role, key=key) for role, key in keys.items()],
        console_eval_dir=eval_dir,
    )
    core = build_core(settings, pipeline=pipeline)
    try:
        with serving(create_app(settings, core=core)) as port:
            yield LiveServer(
                url=f"http://127.0.0.1:{port}", operator_key=keys["operator"], robot_key=keys["robot"]
            )
    finally:
        core.close()


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    sync_playwright = _browser_or_skip()
    with sync_playwright() as playwright:
        # --no-sandbox: CI runs as root, where Chromium's sandbox cannot start. The fake media flags give
        # getUserMedia a synthetic camera (a test pattern) without a permission prompt.
        args = ["--no-sandbox", "--use-fake-device-for-media-stream", "--use-fake-ui-for-media-stream"]
        launched = playwright.chromium.launch(executable_path=CHROMIUM, headless=True, args=args)
        yield launched
        launched.close()


@dataclass
class Page:
    """A browser page that refuses (and records) every request to a host other than the server's."""

    page: Any
    outside: list[str]


@pytest.fixture
def page(browser: Any, live: LiveServer) -> Iterator[Page]:
    context = browser.new_context(viewport={"width": 1280, "height": 860})
    outside: list[str] = []
    origin = live.url

    def guard(route: Any) -> None:
        url = route.request.url
        if url.startswith(origin) or url.startswith(("data:", "blob:")):
            route.continue_()
        else:
            outside.append(url)
            route.abort()

    context.route("**/*", guard)
    opened = context.new_page()
    yield Page(page=opened, outside=outside)
    context.close()


def screenshot(page: Any, name: str, tmp_path: Path) -> Path:
    folder = SCREENSHOTS or tmp_path
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.png"
    page.screenshot(path=str(path), full_page=False)
    return path
