"""Every asset the docs and the console reference is served by this app (no CDN), and answers 200.

The browser tests (tests/browser) load the same pages in Chromium with other hosts cut off; this check
runs everywhere, without a browser.
"""

from __future__ import annotations

import re
from urllib.parse import urljoin

import pytest
from fastapi.testclient import TestClient

REFERENCE = re.compile(r"""(?:src|href)\s*=\s*["']([^"']+)["']|url\(\s*["']?([^"')]+)["']?\s*\)""")


def _references(text: str) -> list[str]:
    return [a or b for a, b in REFERENCE.findall(text)]


@pytest.mark.parametrize("page", ["/docs", "/redoc", "/console/"])
def test_every_asset_is_local_and_served(client: TestClient, page: str) -> None:
    response = client.get(page)
    assert response.status_code == 200
    assert "default-src 'self'" in response.headers["content-security-policy"]
    pending = [urljoin(f"http://testserver{page}", ref) for ref in _references(response.text)]
    seen: set[str] = set()
    while pending:
        url = pending.pop()
        if url in seen or url.startswith("http://testserver/#") or "#" in url.split("/")[-1][:1]:
            continue
        seen.add(url)
        assert url.startswith("http://testserver/"), f"{page} references another host: {url}"
        asset = client.get(url.removeprefix("http://testserver"))
        assert asset.status_code == 200, url
        if url.endswith(".css"):  # stylesheets may reference more (fonts, images)
            pending += [urljoin(url, ref) for ref in _references(asset.text) if not ref.startswith("data:")]
    assert seen, "the page references no asset at all"


def test_console_script_calls_only_this_service() -> None:
    from service.api.web import CONSOLE_DIR

    script = (CONSOLE_DIR / "console.js").read_text(encoding="utf-8")
    assert not re.search(r"https?://", script), "the console must build every URL from its own location"


def test_root_points_to_the_console_and_the_docs(client: TestClient) -> None:
    links = client.get("/").json()
    assert (links["console"], links["docs"], links["redoc"]) == ("/console/", "/docs", "/redoc")
    assert client.get(links["console"]).status_code == 200
    assert client.get("/console", follow_redirects=False).headers["location"].endswith("console/")
